"""How far does DDP drift from one process? 2 gloo processes of batch B against 1 process of batch 2B.

    .venv/bin/python tools/ddp_drift.py [--config small/ofmpnet_swin_t]
        [--batch 2] [--steps 6] [--seed 3] [--floor] [key=value ...]

Writes fresh simulated shards (`ofmpnet.sim.writer.write_dataset`, world seed `--seed`), trains both runs
with `ofmpnet train` on the CPU (fp32, shuffle buffer off) and prints JSON: the drift ratio
||w_ddp - w_single|| / ||w_single - w_init|| of the floating-point weights after `--steps` steps, both
runs' logged losses, and their times. `key=value` overrides go to both runs (e.g.
`trainer.gradient_clip_val=null`, `loss.observed_iou_weight=0`), so that each candidate cause is measured.
`--floor` also runs the single process again on 2 threads (the others run on 1): `floor_ratio`, how far float
rounding alone moves the run, the most that any DDP can be asked for.

The training split is ONE file of `--batches` x 2B scenes: fewer files than consumers is the record split
(record i to consumer i mod 2), so at every step the two ranks together hold exactly the 2B scenes that the
single process holds (rank 0 the even ones, rank 1 the odd ones), epoch after epoch.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def train_args(config: str | Path, data: Path, out: Path, name: str, batch: int, steps: int,
               *overrides: str) -> list[str]:
    """The `ofmpnet train` arguments of one run: CPU, fp32, no shuffle buffer, no validation, a checkpoint
    at the end only."""
    return ["--config", str(config), f"name={name}", f"out_dir={out}", f"data.root={data}",
            f"data.batch_size={batch}", "data.num_workers=0", "data.shuffle_buffer=0", "trainer.accelerator=cpu",
            "trainer.precision=32-true", f"trainer.max_steps={steps}", "trainer.val_every_n_epochs=1000",
            "trainer.num_images=0", "trainer.log_every_n_steps=1", "trainer.progress_bar=false", *overrides]


def initial_weights(config: str | Path, overrides: list[str]) -> dict[str, torch.Tensor]:
    """The module's weights as `ofmpnet train` builds them (seed_everything(seed), then the module)."""
    import lightning as L

    from ofmpnet.run_config import load_run_config
    from ofmpnet.training import OccupancyFlowModule

    run = load_run_config(config, overrides)
    L.seed_everything(run.seed, verbose=False)
    return OccupancyFlowModule(run.to_dict()).state_dict()


def drift(start: dict[str, torch.Tensor], single: dict[str, torch.Tensor],
          ddp: dict[str, torch.Tensor]) -> tuple[float, float, float]:
    """(||ddp - single|| / ||single - start||, ||single - start||, ||ddp - single||) over float weights."""
    keys = [key for key in single if single[key].is_floating_point()]
    moved = torch.cat([(single[key] - start[key]).flatten() for key in keys]).norm()
    apart = torch.cat([(ddp[key] - single[key]).flatten() for key in keys]).norm()
    return float(apart / moved), float(moved), float(apart)


def losses(run_dir: Path) -> list[float]:
    """The logged training loss of each step, in order."""
    from ofmpnet.training import logged

    by_step = logged(run_dir, "train/loss")
    return [by_step[step] for step in sorted(by_step)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="small/ofmpnet_swin_t", help="run config: a path or a built-in name")
    parser.add_argument("--batch", type=int, default=2, help="B: the batch of each DDP rank")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--batches", type=int, default=3, help="global batches in the training file")
    parser.add_argument("--seed", type=int, default=3, help="the simulated world's seed")
    parser.add_argument("--out", type=Path, default=None, help="keep the data and runs here")
    parser.add_argument("--floor", action="store_true",
                        help="also the float-noise floor: the single run again on 2 threads against it")
    parser.add_argument("overrides", nargs="*", help="key=value, for both runs")
    args = parser.parse_args()

    from ofmpnet.checkpoint import read_checkpoint
    from ofmpnet.sim.writer import write_dataset

    out = args.out or Path(tempfile.mkdtemp(prefix="ddp_drift_"))
    data = out / "data"
    write_dataset(data, seed=args.seed, num_scenes=2 * args.batch * args.batches, shards=1,
                  splits=("training", "validation"), overwrite=True)
    env = dict(os.environ)
    report: dict = {"overrides": args.overrides}
    states = {}
    runs = [("single", 2 * args.batch, [], 1), ("ddp", args.batch, ["trainer.devices=2"], 1)]
    if args.floor:
        runs.append(("single_2_threads", 2 * args.batch, [], 2))
    for name, batch, extra, threads in runs:
        started = time.perf_counter()
        command = [sys.executable, "-m", "ofmpnet.cli", "train", "--overwrite",
                   *train_args(args.config, data, out, name, batch, args.steps, *args.overrides, *extra)]
        result = subprocess.run(command, cwd=REPO, env={**env, "OMP_NUM_THREADS": str(threads)},
                                capture_output=True, text=True)
        if result.returncode:
            sys.exit(f"{name} run failed:\n{result.stdout[-4000:]}\n{result.stderr[-4000:]}")
        report[f"{name}_seconds"] = round(time.perf_counter() - started, 1)
        state = read_checkpoint(out / name / "checkpoints" / "last.ckpt")
        assert state["global_step"] == args.steps, state["global_step"]
        states[name] = state["state_dict"]
        report[f"{name}_losses"] = losses(out / name)
    start = initial_weights(args.config, args.overrides)
    report["ratio"], report["moved"], report["apart"] = drift(start, states["single"], states["ddp"])
    if args.floor:
        report["floor_ratio"] = drift(start, states["single"], states["single_2_threads"])[0]
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
