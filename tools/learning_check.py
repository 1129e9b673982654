"""Does every model learn? 200 optimiser steps of each model's small preset on a few scenes, JSON out.

    .venv/bin/python tools/learning_check.py [--records 'sim/tf_example/training/*'] [--steps 200]

The issue's bar: the training loss falls by at least half. Scenes come from `--records` (simulated
shards, say) or, without it, from the random WOMD-schema generator.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import torch

from ofmpnet import models
from ofmpnet.data import read_scenes
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.losses import OccupancyFlowLoss
from ofmpnet.models.registry import count_parameters
from ofmpnet.samples import build_sample


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--records", help="TFRecord glob of scenes (default: random scenes)")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--models", nargs="*", default=None)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.records:
        scenes = list(itertools.islice(read_scenes(args.records), args.scenes))
    else:
        scenes = [random_scene(seed) for seed in range(args.scenes)]
    report = {}
    for name in args.models or models.list_models():
        torch.manual_seed(0)
        model = models.create(name, preset="small")
        if count_parameters(model) == 0:
            continue
        config = model.feature_config
        batch = build_sample(scenes, config)
        inputs, targets = batch.inputs, batch.targets
        loss_fn = OccupancyFlowLoss()
        optimiser = torch.optim.Adam(model.parameters(), lr=args.lr)
        losses = []
        start = time.perf_counter()
        model.train()
        for _ in range(args.steps):
            optimiser.zero_grad()
            loss = loss_fn(model(inputs), targets)["total"]
            loss.backward()
            optimiser.step()
            losses.append(float(loss.detach()))
        first, last = sum(losses[:5]) / 5, sum(losses[-5:]) / 5
        report[name] = {"first_loss": first, "last_loss": last, "ratio": last / first,
                        "halved": last <= first / 2, "seconds": time.perf_counter() - start}
        print(json.dumps({name: report[name]}), flush=True)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
