"""bf16 against fp32 inference on a data set: both evaluations and their largest metric differences, as JSON.

    .venv/bin/python tools/precision_check.py --checkpoint runs/demo/run/checkpoints/last.ckpt \\
        --data 'runs/demo/data/tf_example/validation/*'

Issue 14's bound: AUCs and soft IoUs within 0.005 of fp32, EPE within 0.05.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import torch

from ofmpnet.evaluate import evaluate_models
from ofmpnet.metrics import METRICS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--data", required=True, nargs="+")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows, seconds = {}, {}
    for precision in ("fp32", "bf16"):
        start = time.perf_counter()
        rows[precision] = evaluate_models([args.checkpoint], args.data, precision=precision, num_workers=args.workers,
                                          progress=True)[0]
        seconds[precision] = round(time.perf_counter() - start, 1)
    differences = {metric.key: abs(rows["bf16"][metric.key] - rows["fp32"][metric.key]) for metric in METRICS}
    within = all(value <= (0.05 if key.endswith("epe") else 0.005) for key, value in differences.items())
    print(json.dumps({
        "checkpoint": args.checkpoint, "scenes": rows["fp32"]["num_scenes"], "machine": platform.processor() or
        platform.machine(), "threads": args.threads, "seconds": seconds,
        "fp32": {metric.key: rows["fp32"][metric.key] for metric in METRICS},
        "bf16": {metric.key: rows["bf16"][metric.key] for metric in METRICS},
        "largest_difference": differences, "within_bounds": within,
    }, indent=2))


if __name__ == "__main__":
    main()
