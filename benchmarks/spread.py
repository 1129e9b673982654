"""Speed of `layers.present.spread_flow`, the constant-velocity flow spread on the demo model's hot path,
against the same rings summed with avg_pool2d (how it was written before 82ab406), side by side.

    .venv/bin/python benchmarks/spread.py [--batch 4] [--size 128] [--cells 16] [--threads 1] [--repeat 5]

Both run on the same random boxes and flows of [batch, 8 waypoints] grids; the JSON gives each one's best
seconds of `--repeat` (after one warm-up), the ratio, and their largest difference (they agree to rounding).
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F
from models import best_seconds  # benchmarks/models.py, this script's neighbour

from ofmpnet.models.layers.present import spread_flow


@torch.no_grad()
def spread_flow_avg_pool(flow: torch.Tensor, occupied: torch.Tensor, cells: int) -> torch.Tensor:
    """`spread_flow`'s rings through two avg_pool2d calls each: the plain form, the benchmark's reference."""
    shape = flow.shape
    flow = flow.reshape(-1, 2, *shape[-2:])
    filled = (occupied.reshape(-1, 1, *shape[-2:]) > 0).to(flow.dtype)
    flow = flow * filled
    for _ in range(cells):
        total = F.avg_pool2d(flow, 3, stride=1, padding=1)
        count = F.avg_pool2d(filled, 3, stride=1, padding=1)
        reached = (count > 0) & (filled == 0)
        flow = torch.where(reached, total / count.clamp(min=1e-6), flow)
        filled = torch.maximum(filled, reached.to(flow.dtype))
    return flow.reshape(shape)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=4, help="scenes (the demo's batch: 4)")
    parser.add_argument("--size", type=int, default=128, help="grid cells a side (the small preset's: 128)")
    parser.add_argument("--cells", type=int, default=16, help="spread distance (the model's default: 16)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    generator = torch.Generator().manual_seed(0)
    flow = torch.randn(args.batch, 8, 2, args.size, args.size, generator=generator)
    # About one cell in 30 occupied, as the small grid's boxes are.
    occupied = (torch.rand(args.batch, 8, args.size, args.size, generator=generator) > 0.97).float()
    cpu = torch.device("cpu")
    ours = best_seconds(lambda: spread_flow(flow, occupied, args.cells), cpu, args.repeat, warmup=1)
    reference = best_seconds(lambda: spread_flow_avg_pool(flow, occupied, args.cells), cpu, args.repeat, warmup=1)
    difference = (spread_flow(flow, occupied, args.cells) - spread_flow_avg_pool(flow, occupied, args.cells)).abs()
    print(json.dumps({
        "grids": [args.batch, 8, args.size, args.size], "cells": args.cells, "threads": args.threads,
        "spread_flow_s": round(ours, 4), "avg_pool2d_s": round(reference, 4),
        "speedup": round(reference / ours, 2), "max_abs_difference": difference.max().item(),
    }, indent=2))


if __name__ == "__main__":
    main()
