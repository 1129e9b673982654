"""Throughput of `ofmpnet simulate`: scenes per second written, one process.

    .venv/bin/python benchmarks/simulate.py [--scenes 64] [--recipe default] [--format tf_example]

Writes one validation shard into a temporary folder (generation, serialization, TFRecord writing, as
the command does) and prints JSON: scenes, seconds, scenes per second of wall and of CPU time, and the
share of the CPU time spent simulating (the rest is serializing and writing).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from ofmpnet.data import womd
from ofmpnet.sim import writer
from ofmpnet.sim.world import RECIPES, generate_worlds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--recipe", choices=sorted(RECIPES), default="default")
    parser.add_argument("--format", choices=womd.RECORD_FORMATS, default="tf_example")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as out:
        start, cpu = time.perf_counter(), time.process_time()
        writer.write_dataset(out, seed=args.seed, num_scenes=args.scenes, splits=["validation"],
                             recipe=args.recipe, fmt=args.format)
        total, total_cpu = time.perf_counter() - start, time.process_time() - cpu
    cpu = time.process_time()
    for _ in generate_worlds(args.seed, "validation", range(args.scenes), RECIPES[args.recipe]):
        pass
    simulation_cpu = time.process_time() - cpu
    print(json.dumps({
        "scenes": args.scenes,
        "recipe": args.recipe,
        "format": args.format,
        "seconds": round(total, 3),
        "scenes_per_second": round(args.scenes / total, 2),
        # On a shared machine wall time includes waiting for a core; CPU time is the per-core cost.
        "scenes_per_cpu_second": round(args.scenes / total_cpu, 2),
        "simulation_share_of_cpu": round(min(simulation_cpu / total_cpu, 1.0), 3),
    }))


if __name__ == "__main__":
    main()
