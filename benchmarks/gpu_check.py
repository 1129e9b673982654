"""The prepared GPU check (run by `benchmarks/gpu_check.sh`, at most 8 minutes on one H100 or H200).

    benchmarks/gpu_check.sh [--model ofmpnet_swin_t] [--preset paper] [--max-batch 64] [--steps 10]
                            [--warmup 3] [--scenes 32] [--budget 420] [--no-compile] [--device cuda|cpu]

Prints one JSON object:
- "cuda_tests": the suite's CUDA tests (Waymo grids and metrics on CUDA equal to the CPU's), run by pytest
  in a subprocess: its exit code and summary line;
- "largest_batch": the largest batch of powers of two up to `--max-batch` whose bf16-mixed training step
  (bf16 autocast, the loss in float32, clipping, NAdam: `benchmarks/train.py`'s step) fits in memory;
- "train_step": at that batch, samples/s with `torch.compile` off and on;
- "data_pipeline": one DataLoader worker's samples/s at the preset (`benchmarks/train.py`'s pass), and
  "workers_per_gpu", how many such workers feed the fastest of those steps;
- "device_build" (`data.build_on: device`): a worker's parse alone (records/s), the device's build of whole
  batches (samples/s at batches of 8 and `--scenes`, with their peak memory), and "parse_workers_per_gpu",
  how many parsing workers feed the fastest step, so that one sees whether the loader still limits it.
Probing stops once `--budget` seconds have passed, and says so. On a machine without CUDA it prints
{"cuda": false, "reason": ...} and exits 0 at once, so that the script can sit in CPU-only CI. `--device cpu`
runs the same probing on the CPU (bf16 autocast there), so that the script is tested where no GPU is.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from data_pipeline import record_payloads  # benchmarks/data_pipeline.py, a neighbour too
from train import machine, measure_training, pipeline_pass  # benchmarks/train.py, this script's neighbour

from ofmpnet.data import parse_scene
from ofmpnet.data.io import expand_paths
from ofmpnet.data.womd import split_glob
from ofmpnet.models.base import feature_config_for
from ofmpnet.samples import Batch, ParsedScenes, SampleBuilder, collate
from ofmpnet.sim.writer import write_dataset
from ofmpnet.timing import best_seconds

REPO = Path(__file__).resolve().parents[1]
CUDA_TESTS = ("tests/test_grids.py::test_gpu_grids_equal_cpu_grids", "tests/test_metrics.py::test_cuda_matches_cpu",
              "tests/test_samples.py::test_a_batch_built_on_a_gpu_is_the_cpus")


def cuda_tests() -> dict[str, object]:
    """The suite's CUDA tests, in a subprocess: exit code and pytest's last line."""
    result = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *CUDA_TESTS],
                            cwd=REPO, capture_output=True, text=True)
    lines = result.stdout.strip().splitlines()
    return {"tests": list(CUDA_TESTS), "exit_code": result.returncode, "summary": lines[-1] if lines else ""}


def batches_of(samples: list[Batch], batch_size: int, device: torch.device, count: int = 2) -> list[Batch]:
    """`count` batches of `batch_size` samples on `device`, cycling through `samples`."""
    return [collate([samples[(start * batch_size + i) % len(samples)] for i in range(batch_size)]).to(device)
            for start in range(count)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="ofmpnet_swin_t")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--max-batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=10, help="timed steps per setting")
    parser.add_argument("--warmup", type=int, default=3, help="untimed steps first (compilation falls in them)")
    parser.add_argument("--scenes", type=int, default=32, help="simulated scenes for the pipeline and the batches")
    parser.add_argument("--budget", type=float, default=420, help="seconds after which no new setting starts")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile run")
    parser.add_argument("--device", choices=["cuda", "cpu"], default="cuda",
                        help="cpu: a dry run of the probing, for tests")
    args = parser.parse_args()
    cuda = args.device == "cuda"
    if cuda and not torch.cuda.is_available():
        print(json.dumps({"cuda": False, "reason": f"no CUDA device (torch {torch.__version__}): nothing to check"}))
        return
    started = time.monotonic()
    device = torch.device(args.device)
    out_of_memory = torch.cuda.OutOfMemoryError if cuda else MemoryError
    report: dict[str, object] = {"cuda": cuda, "device": args.device,
                                 "machine": machine(torch.get_num_threads(), cuda=cuda), "model": args.model,
                                 "preset": args.preset, "cuda_tests": cuda_tests()}
    with tempfile.TemporaryDirectory() as out:
        write_dataset(out, seed=0, num_scenes=args.scenes, splits=["training"])
        samples, pipeline = pipeline_pass(split_glob(out, "training"),
                                          feature_config_for(args.preset))
        report["device_build"] = device_build(split_glob(out, "training"), feature_config_for(args.preset), device,
                                              sorted({min(8, args.scenes), args.scenes}))
    report["data_pipeline"] = pipeline

    def measure(batch_size: int, compiled: bool) -> dict[str, float]:
        return measure_training(args.model, args.preset, batches_of(samples, batch_size, device), device, bf16=True,
                                warmup=args.warmup, steps=args.steps, compiled=compiled)

    largest, timings, stopped = None, {}, None
    batch_size = 1
    while batch_size <= args.max_batch:
        if time.monotonic() - started > args.budget:
            stopped = f"budget of {args.budget:.0f} s spent before batch {batch_size}"
            break
        try:
            timings = {"compile_off": measure(batch_size, compiled=False)}
            largest = batch_size
        except out_of_memory:
            break
        finally:
            if cuda:
                torch.cuda.empty_cache()
        batch_size *= 2
    report["largest_batch"] = largest
    if largest is not None and not args.no_compile:
        if time.monotonic() - started > args.budget:
            stopped = stopped or "budget spent before the compiled run"
        else:
            try:
                timings["compile_on"] = measure(largest, compiled=True)
            except out_of_memory:  # compiled graphs can hold more memory than eager
                timings["compile_on"] = {"error": f"out of memory at batch {largest}"}
    report["train_step"] = timings
    rates = [timing["samples_per_second"] for timing in timings.values() if "samples_per_second" in timing]
    if rates:
        report["workers_per_gpu"] = math.ceil(max(rates) / pipeline["samples_per_second_per_worker"])
        report["parse_workers_per_gpu"] = math.ceil(max(rates) / report["device_build"]["parse_records_per_second"])
    report["stopped"] = stopped
    report["seconds"] = round(time.monotonic() - started, 1)
    print(json.dumps(report, indent=2))


def device_build(pattern: str, config, device: torch.device, batch_sizes: list[int]) -> dict[str, object]:
    """The two halves of `data.build_on: device`: a worker's parse (records/s, one thread), and the device's
    build of whole batches (samples/s and peak memory per batch size, the best of 3 after a warm-up)."""
    payloads = record_payloads(expand_paths(pattern))
    start = time.perf_counter()
    scenes = [parse_scene(payload) for payload in payloads]
    parse_seconds = (time.perf_counter() - start) / len(payloads)
    builder = SampleBuilder(config)
    out_of_memory = torch.cuda.OutOfMemoryError if device.type == "cuda" else MemoryError
    batches: dict[str, dict[str, object]] = {}
    for size in batch_sizes:
        parsed = ParsedScenes(scenes[:size])
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        try:
            seconds = best_seconds(lambda parsed=parsed: builder.build(parsed, device), repeat=3, device=device)
        except out_of_memory:
            batches[str(size)] = {"error": f"out of memory at batch {size}"}
            break
        finally:
            if device.type == "cuda":
                torch.cuda.empty_cache()
        batches[str(size)] = {"samples_per_second": size / seconds,
                              "peak_memory_mb": torch.cuda.max_memory_allocated(device) / 2**20
                              if device.type == "cuda" else None}
    return {"parse_records_per_second": 1 / parse_seconds, "batches": batches}


if __name__ == "__main__":
    main()
