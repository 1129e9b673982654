"""The timer of the best-of-N speed figures (`ofmpnet models`, benchmarks/models.py, benchmarks/grids.py): the
best wall time of a call, after warm-up calls, with the GPU synchronised, so that each is taken the same way.
(benchmarks/metrics.py and data_pipeline.py report medians and means, other statistics.) And `machine`, what
a figure was measured on.

The best of several runs, not their mean: on a shared machine a run is only ever slowed by others, so the
minimum is the closest to the call's own cost. Warm-up runs absorb one-time work (allocator growth,
oneDNN primitive creation, torch.compile).
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import torch


def best_seconds(run: Callable[[], object], *, repeat: int = 3, warmup: int = 1,
                 device: torch.device | str | None = None) -> float:
    """The smallest wall time of `repeat` calls of `run`, after `warmup` untimed ones; on a CUDA `device`
    each call ends with a synchronisation, so its kernels are counted."""
    if repeat < 1 or warmup < 0:
        raise ValueError(f"repeat must be at least 1 and warmup at least 0, got {repeat} and {warmup}")
    cuda = device is not None and torch.device(device).type == "cuda"

    def timed() -> float:
        start = time.perf_counter()
        run()
        if cuda:
            torch.cuda.synchronize(device)
        return time.perf_counter() - start

    for _ in range(warmup):
        timed()
    return min(timed() for _ in range(repeat))


def cpu_model() -> str:
    """The CPU's model name, as `lscpu` shows it (from /proc/cpuinfo; the platform's name elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, object]:
    """What this process runs on: the CPU, its cores (those this process may use, and the machine's), torch's
    threads and the versions of torch and Python."""
    return {"cpu": cpu_model(), "cpu_count": os.cpu_count(), "cores_used": len(os.sched_getaffinity(0)),
            "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
            "python": platform.python_version()}
