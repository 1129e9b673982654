"""`MetricsAccumulator`, the metrics of a data set as a `torchmetrics.Metric`: its state is the kernel's
sums and counts, so it merges over DataLoader workers and all-reduces over DDP ranks."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
import torch.distributed as dist
import torchmetrics

from ofmpnet.errors import MetricsError
from ofmpnet.metrics.definitions import (
    COUNTS,
    METRICS,
    WAYPOINT_COUNT_NAMES,
    finalize,
    means,
    statistics_of,
    to_dict,
    waypoint_values,
)
from ofmpnet.metrics.inputs import GridMapping
from ofmpnet.metrics.kernel import FAMILIES, NUM_THRESHOLDS, Stats, waypoint_stats
from ofmpnet.task import TaskConfig


class MetricsAccumulator(torchmetrics.Metric):
    """Data-set metrics from many `update` calls; the state is sums and counts, so it merges and all-reduces.

    By default (the challenge's protocol) every scene is scored alone and `compute` returns the mean
    over scenes of each metric and waypoint count, and `compute_per_waypoint` the same per waypoint.
    With `pooled=True` the AUC bucket counts, IoU and EPE sums and has-occupancy flags are summed over
    all scenes instead, as if the data set were one batch. It reports the metrics registered in
    `METRICS` when it is made. Accumulators of DataLoader workers combine with `merge`.

    Across DDP ranks, as torchmetrics' `sync_on_compute` says (default True): `compute`,
    `compute_per_waypoint` and `num_scenes` sum every state (declared with `dist_reduce_fx="sum"`) with
    torchmetrics' sync, on the device the state lives on (so a CUDA accumulator works under NCCL), then
    restore this process's own, even on an error; inside the caller's own `sync_context()` they read the
    synced state. `compute_per_waypoint` and `num_scenes` take `sync=False` for this process's own alone.
    """

    is_differentiable = False
    higher_is_better = None  # mixed: EPE is better lower, the rest higher (see `METRICS`)
    full_state_update = False

    def __init__(
        self,
        config: TaskConfig,
        *,
        pooled: bool = False,
        device: torch.device | str = "cpu",
        process_group: dist.ProcessGroup | None = None,
        sync_on_compute: bool = True,
    ) -> None:
        super().__init__(process_group=process_group, sync_on_compute=sync_on_compute, compute_with_cache=False)
        # Each reader syncs itself (`_synced`, as `sync_on_compute` says), so that a state the caller synced is
        # used as it is and left synced, and an error restores this process's own; torchmetrics' compute
        # wrapper, which does neither, is told neither to sync nor to unsync (it reads `_to_sync`, which only
        # `forward` resets, unused here, and `_should_unsync`).
        self._to_sync = self._should_unsync = False
        self.config = config
        self.pooled = pooled
        self.metrics = tuple(METRICS)
        self._statistics = statistics_of(self.metrics)
        k, m = config.num_waypoints, len(self.metrics)
        states = {"scene_count": torch.zeros((), dtype=torch.int64)}
        if pooled:  # the `Stats` fields, pooled over scenes
            states.update(
                histograms=torch.zeros(k, FAMILIES, 2, NUM_THRESHOLDS, dtype=torch.int64),
                iou_sums=torch.zeros(k, FAMILIES, 3, dtype=torch.float64),
                epe_sums=torch.zeros(k, 2, dtype=torch.float64),
                has_occupancy=torch.zeros(k, 2, dtype=torch.int64),
                **{_extra_state(metric.key): torch.zeros(k, *metric.statistic_shape, dtype=torch.float64)
                   for metric in self.metrics if metric.statistic is not None},
            )
        else:
            states.update(
                metric_sums=torch.zeros(m + len(COUNTS), dtype=torch.float64),
                # Per metric and waypoint: sum over scenes of the value where it counts, and those scenes.
                waypoint_sums=torch.zeros(m, k, dtype=torch.float64),
                waypoint_counts=torch.zeros(m, k, dtype=torch.int64),
                # Per `COUNTS` entry and waypoint: the scenes that count it.
                count_scenes=torch.zeros(len(COUNTS), k, dtype=torch.int64),
            )
        for name, default in states.items():
            self.add_state(name, default=default, dist_reduce_fx="sum")
        self.to(torch.device(device))

    def update(self, true: GridMapping, pred: GridMapping) -> None:
        """Adds a batch of scenes, given as to `compute_metrics`."""
        stats = waypoint_stats(true, pred, self.config, statistics=self._statistics)
        self.scene_count += stats.histograms.shape[0]
        if self.pooled:
            pooled = stats.pool()
            for name in ("histograms", "iou_sums", "epe_sums", "has_occupancy"):
                getattr(self, name).add_(getattr(pooled, name).to(self.device))
            for key, value in pooled.extra.items():
                state = getattr(self, _extra_state(key))
                if value.shape != state.shape:
                    raise MetricsError(f"metric {key!r}: its statistic has shape {tuple(value.shape)} per scene, "
                                       f"its statistic_shape says {tuple(state.shape)}")
                state.add_(value.to(self.device))
        else:
            values, counted, counts = waypoint_values(stats, self.metrics)
            self.metric_sums += means(values, counted, counts).sum(0).to(self.device)
            self.waypoint_sums += values.sum(0).to(self.device)
            self.waypoint_counts += counted.sum(0).to(self.device)
            self.count_scenes += counts.sum(0).to(self.device)

    def merge(self, other: MetricsAccumulator) -> None:
        """Adds the scenes of another accumulator (of a DataLoader worker, say) to this one."""
        if (not isinstance(other, MetricsAccumulator) or other.pooled != self.pooled
                or [metric.key for metric in other.metrics] != [metric.key for metric in self.metrics]
                or other.config.num_waypoints != self.config.num_waypoints):
            raise MetricsError("cannot merge accumulators of different modes, metrics or waypoint counts")
        self.merge_state({name: value.to(self.device) for name, value in other.metric_state.items()})
        self._update_count += other.update_count

    def compute(self) -> dict[str, float | int]:
        """The metrics of every scene seen (by all ranks, as `sync_on_compute` says; then every rank must call
        it). The state itself is left as it is."""
        with self._synced(None):
            if self.pooled:
                extra = {key: getattr(self, _extra_state(key)) for key in self._statistics}
                return finalize(Stats(self.histograms, self.iou_sums, self.epe_sums, self.has_occupancy, extra),
                                self.metrics)
            # Metrics are means over the scenes; counts stay counts (summed over the scenes).
            divisors = torch.ones_like(self.metric_sums)
            divisors[: len(self.metrics)] = self.scene_count.clamp(min=1)
            return to_dict(self.metric_sums / divisors, self.metrics)

    def compute_per_waypoint(self, sync: bool | None = None) -> list[dict[str, float | int | None]]:
        """One dict per waypoint, in order: each metric's mean over the scenes in which that waypoint
        counts for it, as `compute_metrics` counts waypoints (observed metrics: the scene has observed
        occupancy there; occluded: occluded occupancy; flow, EPE and flow-grounded: occupancy of one
        kind there and at the waypoint before), None where no scene counts it (undefined, `null` in
        JSON); and those scenes' numbers (`WAYPOINT_COUNT_NAMES`). Per-scene mode only; summed over the
        ranks where `sync` (by default as `sync_on_compute`), as for `compute`.

        The counts sum over waypoints to `compute`'s waypoint counts; where every scene counts every
        waypoint, `compute`'s metrics are the means of these over the waypoints.
        """
        if self.pooled:
            raise MetricsError("per-waypoint metrics are means over scenes: use pooled=False")
        with self._synced(sync):
            sums, counts = self.waypoint_sums, self.waypoint_counts
            waypoint_means = (sums / counts.clamp(min=1)).T.tolist()
            defined = (counts > 0).T.tolist()
            return [
                {**{metric.key: mean if ok else None for metric, mean, ok in zip(self.metrics, row, row_defined)},
                 **dict(zip(WAYPOINT_COUNT_NAMES, scenes))}
                for row, row_defined, scenes in zip(waypoint_means, defined, self.count_scenes.T.tolist())
            ]

    def num_scenes(self, sync: bool | None = None) -> int:
        """The number of scenes seen, summed over the ranks where `sync` (as for `compute_per_waypoint`)."""
        with self._synced(sync):
            return int(self.scene_count)

    @contextmanager
    def _synced(self, sync: bool | None) -> Iterator[None]:
        """Inside: the state summed over the process group's ranks when `sync` (None: `sync_on_compute`) and
        torch.distributed is initialised (torchmetrics' `sync`; every rank must enter it), else this
        process's own. After, even on an error, this process's own again (torchmetrics' `unsync`), so that a
        second call does not double-count and updates go on adding this process's scenes. A state the
        caller synced itself (`sync()`, `sync_context()`) is used as it is, and left synced."""
        synced_by_caller = self._is_synced
        wanted = self.sync_on_compute if sync is None else sync
        self.sync(dist_sync_fn=self.dist_sync_fn, should_sync=wanted and not synced_by_caller)
        try:
            yield
        finally:
            self.unsync(should_unsync=self._is_synced and not synced_by_caller)


def _extra_state(key: str) -> str:
    """The state that holds metric `key`'s own statistic, pooled."""
    return f"statistic_{key}"
