"""`ofmpnet demo` (`make demo`): the whole pipeline on this machine, in about a quarter of an hour on 2 CPU
cores: simulate a small WOMD-like data set, train the small Swin-T for a bounded number of steps, score it
beside the constant-velocity baseline on the validation split, render a few scenes, and print the comparison.

The budget is steps (`--train-steps`, 900: six epochs of the 600 scenes at batch 4), so that two demos of one
seed on one machine train the same steps and agree exactly; `--train-time` (11 minutes) only caps a slower or
busier machine, which then stops early, at a step that its speed decides (on a 2-core AMD EPYC the 900 steps
took 8.7-9.4 minutes alone, and a test run beside one pushed it to the 10 minutes the cap was then).

Outputs under `--out` (default `runs/demo`): `data/` (the simulated set, WOMD's layout), `run/` (checkpoints,
TensorBoard and CSV logs), `metrics.json` and `metrics.md` (`ofmpnet evaluate`'s format), `viz/index.html`.
A demo into the `--out` of an earlier one replaces that one's data and run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ofmpnet.commands.options import count, positive_int
from ofmpnet.evaluate import REPORTED_BASELINES, evaluate_models, format_table, write_results
from ofmpnet.run_config import load_run_config
from ofmpnet.sim.writer import write_dataset
from ofmpnet.viz import visualize

DEFAULT_CONFIG = "small/ofmpnet_swin_t"  # a built-in config (`ofmpnet configs`)
HELP = "the whole pipeline in ~15 minutes on a CPU: simulate, train, evaluate beside constant velocity, render"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs/demo", help="output folder (default: runs/demo)")
    parser.add_argument("--config", default=DEFAULT_CONFIG,
                        help=f"training config, a file or a built-in name (default: {DEFAULT_CONFIG})")
    parser.add_argument("--train-scenes", type=positive_int, default=600,
                        help="simulated training scenes (default: 600)")
    parser.add_argument("--val-scenes", type=positive_int, default=200,
                        help="simulated validation scenes (default: 200)")
    parser.add_argument("--train-steps", type=positive_int, default=900,
                        help="training steps (default: 900, six epochs of the default 600 scenes at batch 4)")
    parser.add_argument("--train-time", default="11m",
                        help="training time cap, for a machine too slow for the steps (default: 11m)")
    parser.add_argument("--workers", type=count, default=1, help="data-loader workers and simulator processes")
    parser.add_argument("--seed", type=count, default=0, help="world and training seed (default: 0)")
    parser.add_argument("--pictures", type=positive_int, default=6, help="validation scenes to render (default: 6)")


def run(args: argparse.Namespace) -> int:
    """Runs the demo's five steps, saying what each does, and prints the comparison table."""
    from ofmpnet.training import last_checkpoint, train  # Lightning loads only here

    out = Path(args.out)
    data = out / "data"
    started = time.monotonic()

    def step(number: int, text: str) -> None:
        print(f"\n[{number}/5] {text}  ({time.monotonic() - started:.0f} s so far)", flush=True)

    config = load_run_config(args.config, [  # read and checked before any work
        "name=run", f"out_dir={out}", f"data.root={data}", f"data.num_workers={args.workers}", f"seed={args.seed}",
    ])
    step(1, f"simulating {args.train_scenes} training and {args.val_scenes} validation scenes into {data}")
    for split, scenes, shards in (("training", args.train_scenes, 4), ("validation", args.val_scenes, 2)):
        write_dataset(data, seed=args.seed, num_scenes=scenes, shards=min(shards, scenes), splits=[split],
                      workers=max(args.workers, 1), overwrite=True)

    step(2, f"training {config.model.name} ({config.model.preset}) for {args.train_steps} steps, at most "
            f"{args.train_time} (progress bar below)")
    run_dir = train(config, max_steps=args.train_steps, max_time=args.train_time, overwrite=True)
    checkpoint = last_checkpoint(run_dir)

    validation = config.data.val_paths()
    step(3, f"scoring {checkpoint} and the constant-velocity baselines ({', '.join(REPORTED_BASELINES)}) on the "
            f"{args.val_scenes} validation scenes")
    rows = evaluate_models([checkpoint, *REPORTED_BASELINES], validation,
                           names=[f"{config.model.name} (demo)", *REPORTED_BASELINES],
                           preset=config.model.preset, num_workers=args.workers, progress=True)
    json_path, markdown_path = write_results(rows, out)

    step(4, f"rendering {args.pictures} validation scenes")
    index, _ = visualize(checkpoint, validation, out / "viz", scenes=args.pictures)

    step(5, "done")
    print(format_table(rows))
    print(json.dumps({"metrics": str(json_path), "table": str(markdown_path), "pictures": str(index),
                      "tensorboard": f"tensorboard --logdir {run_dir / 'tensorboard'}",
                      "minutes": round((time.monotonic() - started) / 60, 1)}, indent=2))
    return 0
