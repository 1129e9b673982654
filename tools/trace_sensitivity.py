"""Why float rounding moves training with the trace term on: how concentrated the trace's gradient with
respect to the flow is, and how much it changes when the flow moves by a little.

    .venv/bin/python tools/trace_sensitivity.py [--config small/ofmpnet_swin_t] [--seed 3] [--scenes 4]
        [--smoothing 0,0.001,0.01] [--json]

It simulates `--scenes` training scenes (world `--seed`), builds the config's model at its initial weights and
takes its output on them. For each trace smoothing (`loss.trace_smoothing`) it prints the share of the
squared norm of the trace's gradient (with respect to the output's flow channels) held by the 10 largest
cells, the largest cell's gradient, and the relative change of that gradient when the flow moves by Gaussian
noise of 1e-5, 1e-4 and 1e-3 cells (what 1 against 2 threads, or DDP's reduction order, does after a few
steps). docs/demo.md, "Float rounding and the trace term", has the figures and the training runs beside them
(`tools/ddp_drift.py --floor`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import torch

from ofmpnet import models
from ofmpnet.data.io import expand_paths, read_scenes
from ofmpnet.data.womd import split_glob
from ofmpnet.losses import OccupancyFlowLoss
from ofmpnet.run_config import load_run_config
from ofmpnet.samples import build_sample
from ofmpnet.sim.writer import write_dataset

NOISE = (1e-5, 1e-4, 1e-3)


def trace_gradient(criterion: OccupancyFlowLoss, output: torch.Tensor, targets) -> torch.Tensor:
    """The trace term's gradient with respect to `output`'s flow channels."""
    output = output.clone().requires_grad_(True)
    criterion(output, targets)["trace"].backward()
    return output.grad[:, :, 2:]


def measure(criterion: OccupancyFlowLoss, output: torch.Tensor, targets) -> dict[str, float]:
    """The concentration and the sensitivity of the trace's flow gradient at `output`."""
    gradient = trace_gradient(criterion, output, targets)
    squares = gradient.flatten().square().sort().values
    row = {"top10_share": float(squares[-10:].sum() / squares.sum()), "largest": float(gradient.abs().max())}
    for scale in NOISE:
        noise = torch.zeros_like(output)
        noise[:, :, 2:] = torch.randn(noise[:, :, 2:].shape, generator=torch.Generator().manual_seed(1)) * scale
        moved = trace_gradient(criterion, output + noise, targets)
        row[f"change_at_{scale:g}"] = float((moved - gradient).norm() / gradient.norm())
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="small/ofmpnet_swin_t", help="run config: a path or a built-in name")
    parser.add_argument("--seed", type=int, default=3, help="world seed (default: 3)")
    parser.add_argument("--scenes", type=int, default=4, help="scenes in the batch (default: 4)")
    parser.add_argument("--smoothing", default="0,0.001,0.01", help="trace smoothings, comma-separated")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    run = load_run_config(args.config, [f"seed={args.seed}"])
    torch.manual_seed(run.seed)
    model = models.create(run.model.name, preset=run.model.preset, **run.model.overrides)
    with tempfile.TemporaryDirectory() as temp:
        write_dataset(Path(temp), seed=args.seed, num_scenes=args.scenes, shards=1, splits=["training"])
        sample = build_sample(list(read_scenes(expand_paths(split_glob(Path(temp), "training")))), model.feature_config)
    with torch.no_grad():
        output = model(sample.inputs)
    rows = {}
    for smoothing in (float(part) for part in args.smoothing.split(",") if part):
        criterion = OccupancyFlowLoss(dataclasses.replace(run.loss, trace_smoothing=smoothing))
        rows[f"{smoothing:g}"] = measure(criterion, output, sample.targets)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print("| trace smoothing | top 10 cells' share | largest | " + " | ".join(f"change at {s:g}" for s in NOISE) + " |")
    print("| ---: | ---: | ---: |" + " ---: |" * len(NOISE))
    for smoothing, row in rows.items():
        print(f"| {smoothing} | {row['top10_share']:.3f} | {row['largest']:.3g} | "
              + " | ".join(f"{row[f'change_at_{s:g}']:.2g}" for s in NOISE) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
