"""The timer of the best-of-N speed figures (`ofmpnet models`, benchmarks/models.py, benchmarks/grids.py): the
best wall time of a call, after warm-up calls, with the GPU synchronised, so that each is taken the same way.
(benchmarks/metrics.py and data_pipeline.py report medians and means, other statistics.)

The best of several runs, not their mean: on a shared machine a run is only ever slowed by others, so the
minimum is the closest to the call's own cost. Warm-up runs absorb one-time work (allocator growth,
oneDNN primitive creation, torch.compile).
"""

from __future__ import annotations

import time
from collections.abc import Callable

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
