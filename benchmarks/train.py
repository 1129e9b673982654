"""Training speed: data-pipeline samples per second per worker, and optimizer-step samples per second.

    .venv/bin/python benchmarks/train.py [--models ofmpnet_swin_t] [--presets small,paper] [--batch-size 2]
                                         [--device auto|cpu|cuda] [--threads 2] [--steps 5] [--cuda-steps 20]
                                         [--warmup 2] [--scenes 16]

Simulates `--scenes` scenes (`ofmpnet.sim.writer.write_dataset`, the `ofmpnet simulate` path) into a
temporary folder, then for each preset:

- data pipeline: a full pass of `SceneShards(path, SampleBuilder(feature_config_for(preset)))` with
  num_workers=0 and one torch thread, after one warm-up sample: what one DataLoader worker does (read,
  parse, build ModelInputs and Targets). The same measurement as `data_pipeline.py`, at each preset and
  on simulated scenes rather than random WOMD-sized ones.
- training steps: the samples of that pass, collated into `--batch-size` batches (built once, moved to
  the device once), drive full optimizer steps of each model: forward, `OccupancyFlowLoss`, backward,
  gradient-norm clipping at 5 and a NAdam step (the trainer's defaults). CPU: float32 and bf16 autocast
  with `--threads` intra-op threads. CUDA (when present): fp32 and bf16 autocast. `--warmup` steps are
  excluded; the timed steps are bracketed by CUDA synchronisation. `workers_to_keep_up` is how many
  DataLoader workers (at the measured per-worker rate) would feed that step rate.

Prints one JSON object: the machine and a list of results. Lightning's own overhead is not measured.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import tempfile
import time
from collections.abc import Callable

import torch

from ofmpnet import models
from ofmpnet.data import SceneShards
from ofmpnet.data.womd import split_glob
from ofmpnet.losses import OccupancyFlowLoss
from ofmpnet.model_inputs import FeatureConfig
from ofmpnet.models.base import feature_config_for
from ofmpnet.run_config import OptimizerSection, TrainerSection
from ofmpnet.samples import Batch, SampleBuilder, collate
from ofmpnet.sim.writer import write_dataset

GRADIENT_CLIP = TrainerSection().gradient_clip_val  # the trainer's default (norm clipping)


def pipeline_pass(path: str, config: FeatureConfig) -> tuple[list[Batch], dict[str, object]]:
    """One worker's pass over `path` at `config`, one torch thread: the samples and their rate."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        builder = SampleBuilder(config)
        builder(next(iter(SceneShards(path))))  # warm-up
        start = time.perf_counter()
        samples = list(SceneShards(path, builder))
        seconds = time.perf_counter() - start
    finally:
        torch.set_num_threads(threads)
    return samples, {
        "samples": len(samples),
        "threads": 1,
        "input_grid": [config.input_height_cells, config.input_width_cells],
        "output_grid": [config.task.grid_height_cells, config.task.grid_width_cells],
        "samples_per_second_per_worker": round(len(samples) / seconds, 3),
    }


def make_batches(samples: list[Batch], batch_size: int, device: torch.device) -> list[Batch]:
    """Full batches of consecutive samples, on `device`."""
    if len(samples) < batch_size:
        raise ValueError(f"{len(samples)} scenes cannot fill a batch of {batch_size}: raise --scenes")
    return [collate(samples[i:i + batch_size]).to(device)
            for i in range(0, len(samples) - batch_size + 1, batch_size)]


def steps_seconds(step: Callable[[Batch], None], batches: list[Batch], device: torch.device, warmup: int,
                  steps: int) -> float:
    """Wall seconds of `steps` calls of `step` (cycling through `batches`) after `warmup` calls."""
    def run(count: int, offset: int) -> float:
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        for index in range(count):
            step(batches[(offset + index) % len(batches)])
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - start

    run(warmup, 0)
    return run(steps, warmup)


def measure_training(name: str, preset: str, batches: list[Batch], device: torch.device, bf16: bool, warmup: int,
                     steps: int, compiled: bool = False) -> dict[str, float]:
    """Seconds per optimizer step and samples per second of one model in one setting; `compiled` runs the
    forward through `torch.compile` (its compilation falls in the warm-up steps)."""
    torch.manual_seed(0)
    model = models.create(name, preset).to(device).train()
    forward = torch.compile(model) if compiled else model
    loss_fn = OccupancyFlowLoss()
    optimiser = torch.optim.NAdam(model.parameters(), lr=OptimizerSection().lr)
    autocast = (lambda: torch.autocast(device.type, dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext

    def train_step(batch: Batch) -> None:
        with autocast():
            loss = loss_fn(forward(batch.inputs), batch.targets)["total"]
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), GRADIENT_CLIP)
        optimiser.step()

    seconds = steps_seconds(train_step, batches, device, warmup, steps)
    batch_size = batches[0].inputs.batch_size
    return {"seconds_per_step": round(seconds / steps, 4), "samples_per_second": round(steps * batch_size / seconds, 3)}


def machine(threads: int, cuda: bool) -> dict[str, object]:
    info: dict[str, object] = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "cpu_threads": threads,
        "float32_matmul_precision": torch.get_float32_matmul_precision(),
    }
    if cuda:
        info["gpu"] = torch.cuda.get_device_name()
        info["cuda"] = torch.version.cuda
    return info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="ofmpnet_swin_t", help="comma-separated registered models")
    parser.add_argument("--presets", default="small,paper", help="comma-separated presets (small, paper)")
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                        help="auto: the CPU, and CUDA when present")
    parser.add_argument("--threads", type=int, default=2, help="CPU intra-op threads for training (default: 2)")
    parser.add_argument("--steps", type=int, default=5, help="timed CPU steps per setting")
    parser.add_argument("--cuda-steps", type=int, default=20, help="timed CUDA steps per setting")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps before the timed ones")
    parser.add_argument("--scenes", type=int, default=16, help="simulated scenes (pipeline pass and batches)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    names = [name for name in args.models.split(",") if name]
    presets = [preset for preset in args.presets.split(",") if preset]
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: no CUDA device")
    cuda = args.device != "cpu" and torch.cuda.is_available()
    settings: list[tuple[torch.device, bool, int]] = []  # (device, bf16, timed steps)
    if args.device != "cuda":
        settings += [(torch.device("cpu"), False, args.steps), (torch.device("cpu"), True, args.steps)]
    if cuda:
        settings += [(torch.device("cuda"), False, args.cuda_steps), (torch.device("cuda"), True, args.cuda_steps)]
    torch.set_num_threads(args.threads)

    results: list[dict[str, object]] = []
    with tempfile.TemporaryDirectory() as out:
        write_dataset(out, seed=args.seed, num_scenes=args.scenes, splits=["training"])
        path = split_glob(out, "training")
        for preset in presets:
            samples, pipeline = pipeline_pass(path, feature_config_for(preset))
            results.append({"benchmark": "data_pipeline", "preset": preset, **pipeline})
            per_worker = pipeline["samples_per_second_per_worker"]
            for device, bf16, steps in settings:
                batches = make_batches(samples, args.batch_size, device)
                for name in names:
                    timing = measure_training(name, preset, batches, device, bf16, args.warmup, steps)
                    results.append({
                        "benchmark": "train_step", "model": name, "preset": preset, "device": device.type,
                        "precision": "bf16_autocast" if bf16 else "fp32",
                        **({"threads": args.threads} if device.type == "cpu" else {}),
                        "batch_size": args.batch_size, "warmup_steps": args.warmup, "steps": steps, **timing,
                        "workers_to_keep_up": math.ceil(timing["samples_per_second"] / per_worker),
                    })
                del batches
                if device.type == "cuda":
                    torch.cuda.empty_cache()
    print(json.dumps({"machine": machine(args.threads, cuda), "results": results}, indent=2))


if __name__ == "__main__":
    main()
