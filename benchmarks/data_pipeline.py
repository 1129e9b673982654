"""Data-pipeline speed: what a DataLoader worker spends per sample, and what the device spends, as JSON.

    .venv/bin/python benchmarks/data_pipeline.py [--data GLOB | --random N | --simulated N]
        [--build-on worker device] [--batch-sizes 8 32] [--preset paper] [--threads 1] [--device cpu]

For each `--build-on` (`samples.BUILD_ON`):
- worker: a worker reads and parses each record, builds its sample (`SampleBuilder`) and joins a batch of
  `--batch-sizes` samples (`collate`, as a DataLoader worker does): `worker_ms_per_sample` per batch size,
  `device_ms_per_sample` 0;
- device: a worker only reads, parses and joins the scenes (`worker_ms_per_sample`), and the device builds
  each batch (`SampleBuilder.build`): `device_ms_per_sample` per batch size.

- cache: what `data.cache` (`SampleCache`) stores a sample in (`kb_per_sample`) and takes to read it back
  (`read_ms_per_sample`), beside building it (`build_ms_per_sample`), one sample at a time.

Each build mode with the peak memory of one batch (CUDA: torch's peak allocation; CPU: the growth of the process's peak
resident set, which only grows, so that only the first measurement, the worker mode's largest batch, is a
figure: run `--build-on device` alone for the device's).

Times are medians over the samples (or batches), after one untimed warm-up, on `--threads` intra-op threads
(one worker's share); parsing per kind of record (`Example`, `Scenario`), and `worker_ms_per_sample` over the
records as they come. The records: `--data` (tf.Examples or Scenario protos, real WOMD for instance),
`--random N` random scenes (`data.random_scenes`, the default) or `--simulated N` scenes of the synthetic
world, written to a temporary file. The same records are parsed once per build mode. Prints the CPU model,
torch and the preset's grids with the figures.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from ofmpnet import models
from ofmpnet.data import TFRecordReader, decode_record, parse_scene, write_scenes
from ofmpnet.data.io import expand_paths
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.samples import BUILD_ON, SampleBuilder, SampleCache, collate
from ofmpnet.timing import cpu_model


def _median_ms(items: Sequence, function: Callable, per: int = 1) -> float:
    """Median milliseconds of `function(item)` over `items` (after one untimed call), divided by `per`."""
    function(items[0])
    times = []
    for item in items:
        start = time.perf_counter()
        function(item)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times) / per


def _payloads(args: argparse.Namespace, folder: Path) -> tuple[str, list[bytes]]:
    """What the records are, and their bytes."""
    if args.data:
        paths, what = expand_paths(args.data), f"records {args.data}"
    elif args.simulated:
        from ofmpnet.sim.writer import write_dataset

        write_dataset(folder, seed=0, num_scenes=args.simulated, shards=1, splits=("training",))
        paths, what = expand_paths(str(folder / "tf_example" / "training" / "*")), "simulated scenes"
    else:
        paths, what = [str(folder / "random.tfrecord")], "random scenes"
        write_scenes(paths[0], (random_scene(seed) for seed in range(args.random)))
    return what, record_payloads(paths)[: args.limit]


def record_payloads(paths: Sequence[str]) -> list[bytes]:
    """The bytes of every record of `paths`, in order (what a worker reads before it parses)."""
    payloads = []
    for path in paths:
        with TFRecordReader(path) as records:
            payloads += [record.data for record in records]
    return payloads


def _peak_memory_mb(device: torch.device, run: Callable[[], object]) -> float:
    """The peak memory of `run`: CUDA's peak allocation, or the growth of the process's peak resident set."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        run()
        torch.cuda.synchronize(device)
        return torch.cuda.max_memory_allocated(device) / 2**20
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    run()
    return (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 2**10  # ru_maxrss is in KiB


def _per_batch_size(scenes: list, batch_sizes: list[int], device: torch.device,
                    build: Callable[[list], object], key: str) -> dict:
    """Per batch size: ms a sample of `build` on batches of that many scenes (under `key`), and the peak
    memory of one batch."""
    results = {}
    for size in sorted(batch_sizes, reverse=True):  # the peak resident set only grows: the largest first
        batches = [scenes[start:start + size] for start in range(0, len(scenes) - size + 1, size)]

        def timed(batch: list) -> None:
            build(batch)
            if device.type == "cuda":
                torch.cuda.synchronize(device)

        memory = _peak_memory_mb(device, lambda: timed(batches[0]))
        results[str(size)] = {key: _median_ms(batches, timed, per=size), "batches": len(batches),
                              "peak_memory_mb": memory}
    return dict(sorted(results.items(), key=lambda item: int(item[0])))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--data", help="record files or a glob (tf.Examples or Scenario protos)")
    source.add_argument("--random", type=int, default=40, help="random scenes to write and read (default 40)")
    source.add_argument("--simulated", type=int, help="simulated scenes to write and read")
    parser.add_argument("--limit", type=int, default=200, help="at most this many records (default 200)")
    parser.add_argument("--build-on", nargs="+", choices=[mode for mode in BUILD_ON if mode != "auto"],
                        default=["worker", "device"])
    parser.add_argument("--no-cache", action="store_true", help="leave out the sample cache's figures")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[8, 32])
    parser.add_argument("--preset", default="paper", choices=["paper", "small"])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (one worker's share)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    config = models.create("ofmpnet_swin_t", preset=args.preset).feature_config
    builder = SampleBuilder(config)
    with tempfile.TemporaryDirectory() as folder:
        what, payloads = _payloads(args, Path(folder))
    scenes = [parse_scene(payload) for payload in payloads]
    while len(scenes) < 2 * max(args.batch_sizes):  # a few records: the device batches repeat them
        scenes += scenes[: 2 * max(args.batch_sizes) - len(scenes)]
    kinds: dict[str, list[bytes]] = {}
    for payload in payloads:
        kinds.setdefault(type(decode_record(payload)).__name__, []).append(payload)
    parse_ms = {kind: _median_ms(items, parse_scene) for kind, items in kinds.items()}
    worker_parse_ms = statistics.fmean(parse_ms[type(decode_record(payload)).__name__] for payload in payloads)
    report = {
        "cpu": cpu_model(), "torch": torch.__version__, "threads": args.threads, "build_device": str(device),
        "records": what, "samples": len(payloads), "preset": args.preset,
        "input_grid": [config.input_height_cells, config.input_width_cells],
        "output_grid": [config.task.grid_height_cells, config.task.grid_width_cells],
        "parse_ms_per_record": parse_ms, "build_on": {},
    }
    for mode in sorted(args.build_on, reverse=True):  # worker first: its batches are the larger in memory
        if mode == "worker":
            batches = _per_batch_size(scenes, args.batch_sizes, torch.device("cpu"),
                                      lambda batch: collate([builder(scene) for scene in batch]), "build_ms")
            for figures in batches.values():
                figures.update(worker_ms_per_sample=worker_parse_ms + figures["build_ms"], device_ms_per_sample=0.0)
        else:
            batches = _per_batch_size(scenes, args.batch_sizes, device,
                                      lambda batch: builder.build(collate(batch), device), "device_ms_per_sample")
            for figures in batches.values():
                figures["worker_ms_per_sample"] = worker_parse_ms
        report["build_on"][mode] = batches
    if not args.no_cache:
        report["cache"] = _cache(builder, scenes[: len(payloads)])
    print(json.dumps(report, indent=2))


def _cache(builder: SampleBuilder, scenes: list) -> dict[str, float]:
    """A `SampleCache`'s size a sample, and its read time against the build's, one sample at a time."""
    with tempfile.TemporaryDirectory() as folder:
        cache = SampleCache(builder, folder)
        for scene in scenes:
            cache(scene)  # written
        sizes = [cache.path(scene.scenario_id).stat().st_size for scene in scenes]
        return {"kb_per_sample": statistics.fmean(sizes) / 1024, "read_ms_per_sample": _median_ms(scenes, cache),
                "build_ms_per_sample": _median_ms(scenes, builder)}


if __name__ == "__main__":
    main()
