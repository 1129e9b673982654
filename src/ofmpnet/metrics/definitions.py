"""What each metric is: a descriptor (`Metric`) that says how its per-waypoint value follows from the kernel's
statistics, and the registry `METRICS` that tables, the accumulator, training's monitor and the pictures
read. A new metric is one `METRICS.register(Metric(...))`, in one file: its key, label, direction, count,
value function, and (where the kernel's sums do not suffice) a `Statistic` of its own.

A metric's value at a waypoint is a float32 scalar, as in the reference; its value on a scene or a batch
is the mean over the waypoints its `Count` counts, and over a data set the mean over scenes.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ofmpnet.errors import MetricsError
from ofmpnet.metrics.inputs import GridMapping
from ofmpnet.metrics.kernel import Statistic, Stats, interpolated_pr_auc, waypoint_stats
from ofmpnet.registry import Registry
from ofmpnet.task import TaskConfig


class Count(NamedTuple):
    """Which waypoints of a scene a metric counts, and the names of how many there are: waypoints of a scene
    (`waypoints_key`, in `compute`'s results) and scenes of a waypoint (`scenes_key`, per waypoint)."""

    waypoints_key: str
    scenes_key: str
    counts: Callable[[Stats], torch.Tensor]  # bool [..., K]


def _has_occupancy(kind: int, stats: Stats) -> torch.Tensor:
    return stats.has_occupancy[..., kind] > 0


def _has_flow(stats: Stats) -> torch.Tensor:
    """Flow at waypoint k needs occupancy of one kind at k and at k-1; the present (k = -1) has both."""
    has = stats.has_occupancy > 0  # [..., K, 2]
    has_before = torch.cat([torch.ones_like(has[..., :1, :]), has[..., :-1, :]], dim=-2)
    return (has & has_before).any(-1)


OBSERVED = Count("num_waypoints_with_observed_occupancy", "num_scenes_with_observed_occupancy",
                 functools.partial(_has_occupancy, 0))
OCCLUDED = Count("num_waypoints_with_occluded_occupancy", "num_scenes_with_occluded_occupancy",
                 functools.partial(_has_occupancy, 1))
FLOW = Count("num_waypoints_with_flow", "num_scenes_with_flow", _has_flow)
COUNTS = (OBSERVED, OCCLUDED, FLOW)
COUNT_NAMES = tuple(count.waypoints_key for count in COUNTS)
# Per waypoint: how many scenes the observed, occluded and flow metrics' means are over.
WAYPOINT_COUNT_NAMES = tuple(count.scenes_key for count in COUNTS)


@dataclass(frozen=True)
class Metric:
    """A metric: its key in results, its label in tables, which way is better, the `Count` of the waypoints
    it is averaged over (by its `scenes_key`, e.g. "num_scenes_with_flow"), and its value per waypoint,
    float64 [..., K] from `Stats` with leading dims [...] (0 where undefined: the count decides). A metric
    that needs sums the kernel does not hold gives a `statistic`, of `statistic_shape` per scene and waypoint,
    whose output `value` reads as `stats.extra[key]`. Functions must pickle (module-level, or a
    `functools.partial` of one) to cross into DataLoader workers."""

    key: str
    label: str
    higher_is_better: bool
    counted_by: str
    value: Callable[[Stats], torch.Tensor]
    statistic: Statistic | None = None
    statistic_shape: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if self.counted_by not in WAYPOINT_COUNT_NAMES:
            raise MetricsError(f"metric {self.key!r}: counted_by must be one of {WAYPOINT_COUNT_NAMES}, "
                               f"got {self.counted_by!r}")


def _auc(family: int, stats: Stats) -> torch.Tensor:
    return interpolated_pr_auc(stats.histograms[..., family, :, :])


def _soft_iou(family: int, stats: Stats) -> torch.Tensor:
    intersection, pred_sum, true_sum = stats.iou_sums[..., family, :].unbind(-1)
    union = pred_sum + true_sum - intersection
    return torch.where(union != 0, intersection / union, 0)


def _end_point_error(stats: Stats) -> torch.Tensor:
    epe_sum, flow_cells = stats.epe_sums.unbind(-1)
    return torch.where(flow_cells > 0, epe_sum / flow_cells, 0)


_partial = functools.partial
# The seven challenge metrics in the order of the paper's tables and of Waymo's OccupancyFlowMetrics proto;
# the kernel's families are observed (0), occluded (1) and flow-grounded (2) occupancy.
CHALLENGE_METRICS = (
    Metric("vehicles_observed_auc", "observed AUC", True, OBSERVED.scenes_key, _partial(_auc, 0)),
    Metric("vehicles_observed_iou", "observed soft IoU", True, OBSERVED.scenes_key, _partial(_soft_iou, 0)),
    Metric("vehicles_occluded_auc", "occluded AUC", True, OCCLUDED.scenes_key, _partial(_auc, 1)),
    Metric("vehicles_occluded_iou", "occluded soft IoU", True, OCCLUDED.scenes_key, _partial(_soft_iou, 1)),
    Metric("vehicles_flow_epe", "EPE", False, FLOW.scenes_key, _end_point_error),
    Metric("vehicles_flow_warped_occupancy_auc", "flow-grounded AUC", True, FLOW.scenes_key, _partial(_auc, 2)),
    Metric("vehicles_flow_warped_occupancy_iou", "flow-grounded soft IoU", True, FLOW.scenes_key,
           _partial(_soft_iou, 2)),
)
METRIC_NAMES = tuple(metric.key for metric in CHALLENGE_METRICS)
# The other keys of a result row beside the metrics and counts (`ofmpnet.evaluate`), which no metric may take.
RESERVED_KEYS = ("name", "model", "source", "num_scenes", "processes", "per_waypoint")


# The metrics every table and accumulator reports, in order: the challenge's seven, then those registered
# (`METRICS.register`; an accumulator made before keeps the metrics it was made with). No metric may take the
# name of a count or of another key of a result row.
METRICS: Registry[Metric] = Registry(CHALLENGE_METRICS, "metric", MetricsError,
                                     reserved=(*COUNT_NAMES, *WAYPOINT_COUNT_NAMES, *RESERVED_KEYS))


def statistics_of(metrics: Sequence[Metric]) -> dict[str, Statistic]:
    """The statistics of their own that `metrics` need from the kernel, by metric key."""
    return {metric.key: metric.statistic for metric in metrics if metric.statistic is not None}


def waypoint_values(stats: Stats, metrics: Sequence[Metric]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each waypoint's value of each metric, float64 [..., M, K] (0 where it does not count); whether it
    counts, bool [..., M, K]; and each `COUNTS` entry's counted waypoints, bool [..., 3, K]; from statistics
    with leading dims [...]."""
    counts = torch.stack([count.counts(stats) for count in COUNTS], dim=-2)
    counted = counts[..., [WAYPOINT_COUNT_NAMES.index(metric.counted_by) for metric in metrics], :]
    values = torch.stack([metric.value(stats) for metric in metrics], dim=-2)
    # Each waypoint's value is a float32 scalar in the reference.
    return values.float().double() * counted, counted, counts


def means(values: torch.Tensor, counted: torch.Tensor, counts: torch.Tensor) -> torch.Tensor:
    """[..., M + 3] from `waypoint_values`: each metric's mean over its counted waypoints (a float32 scalar in
    the reference), then the number of waypoints of each of `COUNTS`."""
    numbers = counted.sum(-1).double()
    metric_means = torch.where(numbers > 0, values.sum(-1) / numbers.clamp(min=1), 0).float().double()
    return torch.cat([metric_means, counts.sum(-1).double()], dim=-1)


def to_dict(values: torch.Tensor, metrics: Sequence[Metric]) -> dict[str, float | int]:
    """Names the values of `means`: the metrics, then the counts (ints)."""
    numbers = values.tolist()
    result: dict[str, float | int] = {metric.key: number for metric, number in zip(metrics, numbers)}
    result.update({name: int(round(count)) for name, count in zip(COUNT_NAMES, numbers[len(metrics):])})
    return result


def finalize(stats: Stats, metrics: Sequence[Metric]) -> dict[str, float | int]:
    """The metrics and counts of statistics without leading dims (one scene, or pooled)."""
    return to_dict(means(*waypoint_values(stats, metrics)), metrics)


def compute_metrics(true: GridMapping, pred: GridMapping, config: TaskConfig, *,
                    check_probabilities: bool = True) -> dict[str, float | int]:
    """The challenge's vehicle metrics of one batch, as one call of Waymo's `compute_occupancy_flow_metrics`
    (and any registered in `METRICS`).

    `true` holds observed, occluded and flow-origin occupancy [B,K,H,W,1] and flow [B,K,H,W,2]; `pred`
    holds observed and occluded occupancy and flow. Numpy arrays or torch tensors on any device (the
    work runs on the first tensor's device); arrays without the batch axis mean B=1. The cells of the
    whole batch are pooled into one AUC and one IoU per waypoint.

    Occupancy outside [0, 1] is refused (logits, most often); `check_probabilities=False` scores it as
    the reference does, which clips it for the AUC only.
    """
    metrics = tuple(METRICS)
    stats = waypoint_stats(true, pred, config, check_probabilities, statistics_of(metrics))
    return finalize(stats.pool(), metrics)
