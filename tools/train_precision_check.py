"""Does bf16 autocast keep the CPU loss curve, and is it faster? fp32 against bf16-mixed training, as JSON.

    .venv/bin/python tools/train_precision_check.py [--config small/ofmpnet_swin_t]
        [--steps 50] [--scenes 64] [--batch 4] [--seed 3] [--threads 2] [--floor] [key=value ...]

Writes fresh simulated shards (world seed `--seed`), trains the config twice with `ofmpnet train` on the CPU
from the same initial weights and data order, `trainer.precision=32-true` and `bf16-mixed` (the loss itself
stays float32), and prints both runs' per-step losses, the largest relative difference per step and of the
10-step moving averages, and each run's training samples/s (Lightning's, first batch excluded). Issue 14's
bound: the first 50 steps within 2% of fp32. `--floor` also runs fp32 again on one thread: how far float
rounding alone moves the curve, the least that any precision can be asked for.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from ddp_drift import REPO, losses, train_args  # tools/ddp_drift.py, this script's neighbour

WINDOW = 10  # steps of the moving average


def moving_average(values: list[float]) -> list[float]:
    return [sum(values[i:i + WINDOW]) / WINDOW for i in range(len(values) - WINDOW + 1)]


def largest_relative(reference: list[float], other: list[float]) -> float:
    return max(abs(b - a) / abs(a) for a, b in zip(reference, other))


def samples_per_second(run_dir: Path) -> float:
    """The last `train/samples_per_s` the run logged (its epoch's mean rate)."""
    from ofmpnet.training import logged

    rates = logged(run_dir, "train/samples_per_s")
    return rates[max(rates)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="small/ofmpnet_swin_t", help="run config: a path or a built-in name")
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--scenes", type=int, default=64, help="simulated training scenes")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--seed", type=int, default=3, help="the simulated world's seed")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="keep the data and runs here")
    parser.add_argument("--floor", action="store_true", help="also fp32 on one thread against fp32")
    parser.add_argument("overrides", nargs="*", help="key=value, for every run")
    args = parser.parse_args()

    from ofmpnet.sim.writer import write_dataset

    out = args.out or Path(tempfile.mkdtemp(prefix="train_precision_"))
    data = out / "data"
    write_dataset(data, seed=args.seed, num_scenes=args.scenes, shards=2, splits=("training", "validation"),
                  overwrite=True)
    runs = [("fp32", "32-true", args.threads), ("bf16", "bf16-mixed", args.threads)]
    if args.floor:
        runs.append(("fp32_1_thread", "32-true", 1))
    report: dict = {"config": str(args.config), "steps": args.steps, "batch": args.batch, "threads": args.threads,
                    "overrides": args.overrides}
    curves = {}
    for name, precision, threads in runs:
        command = [sys.executable, "-m", "ofmpnet.cli", "train", "--overwrite",
                   *train_args(args.config, data, out, name, args.batch, args.steps, *args.overrides),
                   f"trainer.precision={precision}"]
        result = subprocess.run(command, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": str(threads)},
                                capture_output=True, text=True)
        if result.returncode:
            sys.exit(f"{name} run failed:\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}")
        curves[name] = losses(out / name)
        report[f"{name}_samples_per_second"] = round(samples_per_second(out / name), 3)
        report[f"{name}_losses"] = [round(value, 3) for value in curves[name]]
    for name in curves:
        if name != "fp32":
            report[f"{name}_largest_relative_step"] = round(largest_relative(curves["fp32"], curves[name]), 5)
            report[f"{name}_largest_relative_moving_average"] = round(
                largest_relative(moving_average(curves["fp32"]), moving_average(curves[name])), 5)
    report["bf16_speedup"] = round(report["bf16_samples_per_second"] / report["fp32_samples_per_second"], 3)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
