"""Waymo's occupancy-flow challenge metrics in PyTorch, equal to the reference to float32 rounding.

The reference is `compute_occupancy_flow_metrics` of waymo-open-dataset 1.6.1 (the last release whose
flow warp runs; it warps with tensorflow_graphics' `sample`), scoring occupancy with Keras'
`AUC(num_thresholds=100, curve='PR', summation_method='interpolation')` and a soft IoU.

All metrics reduce to per-(scene, waypoint) sufficient statistics. The modules, in the order they build
on each other, as torchmetrics' `functional/` beside its classes:

    inputs       truth and prediction checked against the task (PRED_KEYS, TRUE_KEYS)
    kernel       the statistics of a batch (`Stats`: AUC bucket counts, soft-IoU and EPE sums, has-occupancy
                 flags), functional
    definitions  what each metric is (`Metric`, `Count`), the registry `METRICS` that a new metric joins
                 in one place, and `compute_metrics`, which pools a batch like one reference call
    accumulator  `MetricsAccumulator`, a torchmetrics Metric that averages per-scene metrics (or pools the
                 statistics) over a data set, across DataLoader workers and DDP ranks, overall and per
                 waypoint
    files        metrics of npz files, truth from `build_grids` output
"""

from ofmpnet.metrics.accumulator import MetricsAccumulator
from ofmpnet.metrics.definitions import (
    CHALLENGE_METRICS,
    COUNT_NAMES,
    COUNTS,
    METRIC_NAMES,
    METRICS,
    WAYPOINT_COUNT_NAMES,
    Count,
    Metric,
    compute_metrics,
)
from ofmpnet.metrics.files import metrics_of_files, truth_from_grids
from ofmpnet.metrics.inputs import PRED_KEYS, TRUE_KEYS, GridMapping
from ofmpnet.metrics.kernel import Statistic, Stats

__all__ = [
    "CHALLENGE_METRICS", "COUNTS", "COUNT_NAMES", "METRICS", "METRIC_NAMES", "PRED_KEYS", "TRUE_KEYS",
    "WAYPOINT_COUNT_NAMES", "Count", "GridMapping", "Metric", "MetricsAccumulator", "Statistic",
    "Stats", "compute_metrics", "metrics_of_files", "truth_from_grids",
]
