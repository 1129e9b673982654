"""Does every model learn? 200 optimiser steps of each model's small preset on a few scenes, JSON out.

    .venv/bin/python tools/learning_check.py [--records 'sim/tf_example/training/*'] [--steps 200]
    .venv/bin/python tools/learning_check.py --configs womd/ofmpnet_swin_t womd/as_written/ofmpnet_swin_t
    .venv/bin/python tools/learning_check.py --configs src/ofmpnet/configs/womd/{,as_written/}*.yaml

The issue's bar: the training loss falls by at least half. Scenes come from `--records` (simulated
shards, say) or, without it, from the random WOMD-schema generator. By default each model (`--models`)
trains with the default loss and Adam; `--configs` checks run configs instead: each config's model and
overrides at the small preset, its loss section and its optimizer (at `--lr`), reported by config path.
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
from ofmpnet.losses import LossConfig, OccupancyFlowLoss
from ofmpnet.models.registry import count_parameters
from ofmpnet.run_config import OPTIMIZERS, load_run_config
from ofmpnet.samples import build_sample


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--records", help="TFRecord glob of scenes (default: random scenes)")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--lr", type=float, default=1e-3)
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--models", nargs="*", default=None)
    which.add_argument("--configs", nargs="+", default=None, metavar="PATH",
                       help="run configs: each one's model (small preset), loss and optimizer")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.records:
        scenes = list(itertools.islice(read_scenes(args.records), args.scenes))
    else:
        scenes = [random_scene(seed) for seed in range(args.scenes)]
    if args.configs:
        runs = {}
        for path in args.configs:
            run = load_run_config(path)
            runs[path] = (run.model.name, run.model.overrides, run.loss, run.optimizer.name)
    else:
        runs = {name: (name, {}, LossConfig(), "adam") for name in args.models or models.list_models()}
    report = {}
    for key, (name, overrides, loss_config, optimizer) in runs.items():
        torch.manual_seed(0)
        model = models.create(name, preset="small", **overrides)
        if count_parameters(model) == 0:
            continue
        batch = build_sample(scenes, model.feature_config, classes=model.output_classes)
        inputs, targets = batch.inputs, batch.targets
        loss_fn = OccupancyFlowLoss(loss_config)
        optimiser = OPTIMIZERS[optimizer](model.parameters(), lr=args.lr)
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
        report[key] = {"model": name, "optimizer": optimizer, "first_loss": first, "last_loss": last,
                       "ratio": last / first, "halved": last <= first / 2, "seconds": time.perf_counter() - start}
        print(json.dumps({key: report[key]}), flush=True)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
