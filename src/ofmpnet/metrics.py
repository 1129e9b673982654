"""Waymo's occupancy-flow challenge metrics in PyTorch, equal to the reference to float32 rounding.

The reference is `compute_occupancy_flow_metrics` of waymo-open-dataset 1.6.1 (the last release whose
flow warp runs; it warps with tensorflow_graphics' `sample`), scoring occupancy with Keras'
`AUC(num_thresholds=100, curve='PR', summation_method='interpolation')` and a soft IoU.

Every float32 operation that decides a cell's value (clipping, the AUC bucket, the bilinear flow
warp) is the reference's, in its order, so the AUC bucket counts are the reference's integers.
Sums differ only in rounding: per slice in float32 (torch's pairwise sums, as accurate as TF's),
flow errors and everything across slices in float64. True flow is sparse, so the flow error is
computed on the cells that have one; everything else is dense.

All metrics reduce to per-(scene, waypoint) sufficient statistics (`_Stats`): AUC bucket counts,
soft-IoU sums, EPE sums and has-occupancy flags. `compute_metrics` pools them over its batch, like
one reference call; `MetricsAccumulator` averages per-scene metrics (or pools the statistics) over a
data set, across DataLoader workers and DDP ranks, overall and per waypoint.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
import torch.distributed as dist
import torchmetrics

from ofmpnet.errors import MetricsError
from ofmpnet.grids import waypoint_key
from ofmpnet.task import TaskConfig

# Per waypoint: how many scenes the observed, occluded and flow metrics' means are over.
WAYPOINT_COUNT_NAMES = (
    "num_scenes_with_observed_occupancy",
    "num_scenes_with_occluded_occupancy",
    "num_scenes_with_flow",
)


class Metric(NamedTuple):
    """What a table needs to know of a challenge metric: its key in results, its label, which way is
    better, and which per-waypoint count (`WAYPOINT_COUNT_NAMES`) says over how many scenes its mean is."""

    key: str
    label: str
    higher_is_better: bool
    counted_by: str


_OBSERVED, _OCCLUDED, _FLOW = WAYPOINT_COUNT_NAMES
# The seven metrics in the order of the paper's tables and of Waymo's OccupancyFlowMetrics proto.
METRICS = (
    Metric("vehicles_observed_auc", "observed AUC", True, _OBSERVED),
    Metric("vehicles_observed_iou", "observed soft IoU", True, _OBSERVED),
    Metric("vehicles_occluded_auc", "occluded AUC", True, _OCCLUDED),
    Metric("vehicles_occluded_iou", "occluded soft IoU", True, _OCCLUDED),
    Metric("vehicles_flow_epe", "EPE", False, _FLOW),
    Metric("vehicles_flow_warped_occupancy_auc", "flow-grounded AUC", True, _FLOW),
    Metric("vehicles_flow_warped_occupancy_iou", "flow-grounded soft IoU", True, _FLOW),
)
METRIC_BY_KEY = {metric.key: metric for metric in METRICS}
# The order the reference computes them in (the AUCs, then the IoUs), which the kernels and states keep.
METRIC_NAMES = tuple(METRICS[i].key for i in (0, 2, 1, 3, 4, 5, 6))
COUNT_NAMES = (
    "num_waypoints_with_observed_occupancy",
    "num_waypoints_with_occluded_occupancy",
    "num_waypoints_with_flow",
)
NAMES = METRIC_NAMES + COUNT_NAMES
# Channels of each input; the truth also holds the flow-origin occupancy that the predicted flow warps.
PRED_KEYS = {"observed_occupancy": 1, "occluded_occupancy": 1, "flow": 2}
TRUE_KEYS = {**PRED_KEYS, "flow_origin_occupancy": 1}

NUM_THRESHOLDS = 100  # Keras' thresholds: -eps, 1/99, ..., 98/99, 1 + eps
_FAMILIES = 3  # occupancy scored by AUC and IoU: observed, occluded, flow-grounded
_PAD = 2  # zero rings around the flow origin: one from the metrics module, one from `sample`
_LANES = 8  # histogram copies per slice, see `_ChunkKernel.__init__`
# Rows of `_waypoint_values` whose counts are COUNT_NAMES and WAYPOINT_COUNT_NAMES: observed, occluded, flow.
_COUNT_ROWS = [
    METRIC_NAMES.index(name) for name in ("vehicles_observed_auc", "vehicles_occluded_auc", "vehicles_flow_epe")
]
_TINY = float(np.finfo(np.float32).tiny)
_EXACT_INT = 2**24  # float32 holds every integer below this
# Cells per chunk of slices: one slice on CPU (its ~100 passes stay in cache), many on accelerators.
_CHUNK_CELLS = {"cpu": 2**16, "accelerator": 2**22}

Grids = Mapping[str, "np.ndarray | torch.Tensor"]


class _Stats(NamedTuple):
    """Sufficient statistics per scene and waypoint; leading dims [...] are scenes (none once pooled).

    F = 3 families: observed, occluded and flow-grounded occupancy.
    """

    histograms: torch.Tensor  # int64 [..., K, F, 2, 100]: cells per (truth zero / non-zero, AUC bucket)
    iou_sums: torch.Tensor  # float64 [..., K, F, 3]: sum(pred * true), sum(pred), sum(true)
    epe_sums: torch.Tensor  # float64 [..., K, 2]: sum of end-point errors, cells with true flow
    has_occupancy: torch.Tensor  # int64 [..., K, 2]: scenes with true observed / occluded occupancy

    def pool(self) -> _Stats:
        """Sums over the leading (scene) axis: the statistics of one reference call on the batch."""
        return _Stats(*(field.sum(0) for field in self))


def compute_metrics(true: Grids, pred: Grids, config: TaskConfig, *,
                    check_probabilities: bool = True) -> dict[str, float | int]:
    """The challenge's vehicle metrics of one batch, as one call of Waymo's `compute_occupancy_flow_metrics`.

    `true` holds observed, occluded and flow-origin occupancy [B,K,H,W,1] and flow [B,K,H,W,2]; `pred`
    holds observed and occluded occupancy and flow. Numpy arrays or torch tensors on any device (the
    work runs on the first tensor's device); arrays without the batch axis mean B=1. The cells of the
    whole batch are pooled into one AUC and one IoU per waypoint.

    Occupancy outside [0, 1] is refused (logits, most often); `check_probabilities=False` scores it as
    the reference does, which clips it for the AUC only.
    """
    return _to_dict(_finalize(_waypoint_stats(true, pred, config, check_probabilities).pool()))


class MetricsAccumulator(torchmetrics.Metric):
    """Data-set metrics from many `update` calls; the state is sums and counts, so it merges and all-reduces.

    By default (the challenge's protocol) every scene is scored alone and `compute` returns the mean
    over scenes of each metric and waypoint count, and `compute_per_waypoint` the same per waypoint.
    With `pooled=True` the AUC bucket counts, IoU and EPE sums and has-occupancy flags are summed over
    all scenes instead, as if the data set were one batch. Accumulators of DataLoader workers combine
    with `merge`. It is a `torchmetrics.Metric`: every state is declared with `add_state(...,
    dist_reduce_fx="sum")`, and across DDP ranks `compute`, `compute_per_waypoint` and `num_scenes`
    sum the states with torchmetrics' sync (gathered on the device the state lives on, so a CUDA
    accumulator works under NCCL), then restore this process's own.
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
    ) -> None:
        # Each of `compute`, `compute_per_waypoint` and `num_scenes` syncs (or not) itself, and its result
        # depends on its `sync` argument, so torchmetrics' compute wrapper neither syncs nor caches.
        super().__init__(process_group=process_group, sync_on_compute=False, compute_with_cache=False)
        self.config = config
        self.pooled = pooled
        k = config.num_waypoints
        states = {"scene_count": torch.zeros((), dtype=torch.int64)}
        if pooled:  # the `_Stats` fields, pooled over scenes
            states.update(
                histograms=torch.zeros(k, _FAMILIES, 2, NUM_THRESHOLDS, dtype=torch.int64),
                iou_sums=torch.zeros(k, _FAMILIES, 3, dtype=torch.float64),
                epe_sums=torch.zeros(k, 2, dtype=torch.float64),
                has_occupancy=torch.zeros(k, 2, dtype=torch.int64),
            )
        else:
            states.update(
                metric_sums=torch.zeros(len(NAMES), dtype=torch.float64),
                # Per metric and waypoint: sum over scenes of the value where it counts, and those scenes.
                waypoint_sums=torch.zeros(len(METRIC_NAMES), k, dtype=torch.float64),
                waypoint_counts=torch.zeros(len(METRIC_NAMES), k, dtype=torch.int64),
            )
        for name, default in states.items():
            self.add_state(name, default=default, dist_reduce_fx="sum")
        self.to(torch.device(device))

    def update(self, true: Grids, pred: Grids) -> None:
        """Adds a batch of scenes, given as to `compute_metrics`."""
        stats = _waypoint_stats(true, pred, self.config)
        self.scene_count += stats.histograms.shape[0]
        if self.pooled:
            for name, value in stats.pool()._asdict().items():
                getattr(self, name).add_(value.to(self.device))
        else:
            values, counted = _waypoint_values(stats)
            self.metric_sums += _means(values, counted).sum(0).to(self.device)
            self.waypoint_sums += values.sum(0).to(self.device)
            self.waypoint_counts += counted.sum(0).to(self.device)

    def merge(self, other: MetricsAccumulator) -> None:
        """Adds the scenes of another accumulator (of a DataLoader worker, say) to this one."""
        if not isinstance(other, MetricsAccumulator) or other._defaults.keys() != self._defaults.keys() or any(
            getattr(other, name).shape != value.shape for name, value in self.metric_state.items()
        ):
            raise MetricsError("cannot merge accumulators of different modes or waypoint counts")
        self.merge_state({name: value.to(self.device) for name, value in other.metric_state.items()})
        self._update_count += other.update_count

    def compute(self, sync: bool = True) -> dict[str, float | int]:
        """The metrics of every scene seen: by all ranks when `sync` and torch.distributed is initialised
        (then every rank must call it), else by this process. The state itself is left as it is."""
        with self._synced(sync):
            if self.pooled:
                return _to_dict(_finalize(_Stats(*(getattr(self, name) for name in _Stats._fields))))
            # Metrics are means over the scenes; counts stay counts (summed over the scenes).
            divisors = torch.ones_like(self.metric_sums)
            divisors[: len(METRIC_NAMES)] = self.scene_count.clamp(min=1)
            return _to_dict(self.metric_sums / divisors)

    def compute_per_waypoint(self, sync: bool = True) -> list[dict[str, float | int]]:
        """One dict per waypoint, in order: each metric's mean over the scenes in which that waypoint
        counts for it, as `compute_metrics` counts waypoints (observed metrics: the scene has observed
        occupancy there; occluded: occluded occupancy; flow, EPE and flow-grounded: occupancy of one
        kind there and at the waypoint before), None where no scene counts it (undefined, `null` in
        JSON); and those scenes' numbers (`WAYPOINT_COUNT_NAMES`). Per-scene mode only; `sync` as for
        `compute`.

        The counts sum over waypoints to `compute`'s waypoint counts; where every scene counts every
        waypoint, `compute`'s metrics are the means of these over the waypoints.
        """
        if self.pooled:
            raise MetricsError("per-waypoint metrics are means over scenes: use pooled=False")
        with self._synced(sync):
            sums, counts = self.waypoint_sums, self.waypoint_counts
            means = (sums / counts.clamp(min=1)).T.tolist()
            defined = (counts > 0).T.tolist()
            return [
                {**{name: mean if ok else None
                    for name, mean, ok in zip(METRIC_NAMES, waypoint_means, waypoint_defined)},
                 **dict(zip(WAYPOINT_COUNT_NAMES, waypoint_counts))}
                for waypoint_means, waypoint_defined, waypoint_counts
                in zip(means, defined, counts[_COUNT_ROWS].T.tolist())
            ]

    def num_scenes(self, sync: bool = True) -> int:
        """The number of scenes seen, by all ranks when `sync` (as for `compute`)."""
        with self._synced(sync):
            return int(self.scene_count)

    @contextmanager
    def _synced(self, sync: bool) -> Iterator[None]:
        """Inside: the state summed over the process group's ranks when `sync` and torch.distributed is
        initialised (torchmetrics' `sync`; every rank must enter it), else this process's own. After, even
        on an error, this process's own again (torchmetrics' `unsync`), so that a second call does not
        double-count and updates go on adding this process's scenes. A state the caller synced itself
        (`sync()`, `sync_context()`) is used as it is, and left synced."""
        synced_by_caller = self._is_synced
        self.sync(dist_sync_fn=self.dist_sync_fn, should_sync=sync and not synced_by_caller)
        try:
            yield
        finally:
            self.unsync(should_unsync=self._is_synced and not synced_by_caller)


def truth_from_grids(grids: Grids) -> dict[str, np.ndarray | torch.Tensor]:
    """`compute_metrics`' truth from `grids.build_grids` output (or a golden grid npz): the
    `waypoint/vehicles/*` grids under the short keys of `TRUE_KEYS`. (A `samples.Targets` gives the same
    with `truth_grids()`.)"""
    missing = [waypoint_key(key) for key in TRUE_KEYS if waypoint_key(key) not in grids]
    if missing:
        raise MetricsError(f"the grids lack {missing}: build them with keys including these (grids.ALL_KEYS does)")
    return {key: grids[waypoint_key(key)] for key in TRUE_KEYS}


def metrics_of_files(
    truth_path: str | os.PathLike, pred_path: str | os.PathLike, config: TaskConfig | str | os.PathLike
) -> dict[str, float | int]:
    """The metrics of a prediction npz against a truth npz, as a JSON-ready dict (`ofmpnet metrics`).

    TRUTH holds `waypoint/vehicles/{observed_occupancy,occluded_occupancy,flow,flow_origin_occupancy}`
    (the golden grid layout), PRED holds `observed_occupancy`, `occluded_occupancy` and `flow`; with
    or without the batch axis. `config` is a TaskConfig or the path of one (textproto or YAML).
    """
    if not isinstance(config, TaskConfig):
        config = TaskConfig.load(config)
    true = _read_npz(truth_path, {waypoint_key(key): key for key in TRUE_KEYS})
    pred = _read_npz(pred_path, {key: key for key in PRED_KEYS})
    try:
        return compute_metrics(true, pred, config)
    except MetricsError as error:  # it names the array as true[...] or pred[...]: name the files too
        raise MetricsError(f"{truth_path} (true) against {pred_path} (pred): {error}") from error


def _read_npz(path: str | os.PathLike, keys: dict[str, str]) -> dict[str, np.ndarray]:
    """The arrays stored in `path` under the keys of `keys`, named by its values; every member is checked
    against its CRC-32 first (numpy does not always: a flip in a header can make it read less than the whole
    member, and a flip in the data would give other values)."""
    try:
        loaded = np.load(Path(path))
    except Exception as error:  # numpy reports a damaged file through many exception types
        raise MetricsError(f"{path}: not a readable npz file: {error}") from error
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        raise MetricsError(f"{path}: not an npz file")
    with loaded as arrays:
        missing = [key for key in keys if key not in arrays.files]
        if missing:
            found = ", ".join(arrays.files[:6]) or "none"
            raise MetricsError(f"{path}: missing array(s) {missing} (it holds {found}; a truth file holds "
                               f"`ofmpnet grids`' {waypoint_key('*')} keys, a prediction file the short keys)")
        try:
            damaged = arrays.zip.testzip()
        except Exception as error:  # zipfile and zlib report damage through several exception types
            raise MetricsError(f"{path}: not a readable npz file: {error}") from error
        if damaged is not None:
            raise MetricsError(f"{path}: its member {damaged!r} fails its CRC check (a damaged copy?)")
        read = {}
        for key, name in keys.items():
            try:
                read[name] = arrays[key]
            except Exception as error:  # numpy's header parser, too, fails in many ways
                raise MetricsError(f"{path}: array {key!r} cannot be read: {error}") from error
        return read


@torch.no_grad()
def _waypoint_stats(true: Grids, pred: Grids, config: TaskConfig, check_probabilities: bool = True) -> _Stats:
    """Per-scene, per-waypoint statistics of every metric, with leading dims [B].

    `_ChunkKernel`s do the work chunk by chunk of (scene, waypoint) slices, writing into family-major
    outputs here.
    """
    device = _device_of(pred, true)
    t = _as_grids(true, TRUE_KEYS, config, "true", device, check_probabilities)
    p = _as_grids(pred, PRED_KEYS, config, "pred", device, check_probabilities)
    b, k, h, w = t["observed_occupancy"].shape[:4]
    if p["observed_occupancy"].shape[0] != b:
        raise MetricsError(f"true has {b} scene(s) but pred has {p['observed_occupancy'].shape[0]}")
    n = b * k
    # Slices: [B*K, H, W] occupancy, [B*K, H, W, 2] flow.
    t = {key: value.reshape(n, h, w, -1).squeeze(-1) for key, value in t.items()}
    p = {key: value.reshape(n, h, w, -1).squeeze(-1) for key, value in p.items()}
    out = _Outputs(
        histograms=torch.empty(_FAMILIES, n, 2, NUM_THRESHOLDS, dtype=torch.int64, device=device),
        iou_sums=torch.empty(3, _FAMILIES, n, device=device),
        epe_sums=torch.empty(n, 2, dtype=torch.float64, device=device),
        has_occupancy=torch.empty(2, n, dtype=torch.int64, device=device),
    )
    size = _chunk_slices(device, h, w)
    kernels: dict[int, _ChunkKernel] = {}
    for start in range(0, n, size):
        slices = min(size, n - start)
        if slices not in kernels:
            kernels[slices] = _ChunkKernel(slices, h, w, device)
        chunk = slice(start, start + slices)
        outputs = _Outputs(out.histograms[:, chunk], out.iou_sums[..., chunk], out.epe_sums[chunk],
                           out.has_occupancy[:, chunk])
        kernels[slices]({key: value[chunk] for key, value in t.items()},
                        {key: value[chunk] for key, value in p.items()}, outputs, (t, p))
    fields = (out.histograms.transpose(0, 1), out.iou_sums.permute(2, 1, 0).double(), out.epe_sums,
              out.has_occupancy.T)
    return _Stats(*(field.reshape(b, k, *field.shape[1:]) for field in fields))


class _Outputs(NamedTuple):
    """What a chunk of S slices writes: histograms [F, S, 2, 100], (sum(pred * true), sum(pred), sum(true))
    [3, F, S], EPE sums [S, 2] and has-occupancy [2, S] (observed, occluded)."""

    histograms: torch.Tensor
    iou_sums: torch.Tensor
    epe_sums: torch.Tensor
    has_occupancy: torch.Tensor


def _chunk_slices(device: torch.device, h: int, w: int) -> int:
    """Slices per chunk: `_CHUNK_CELLS` worth, and few enough that float32 indices stay exact."""
    padded_cells = (h + 2 * _PAD) * (w + 2 * _PAD)
    if padded_cells >= _EXACT_INT:
        raise MetricsError(f"a {h}x{w} grid is too large for float32 cell indices")
    cells = _CHUNK_CELLS["cpu" if device.type == "cpu" else "accelerator"]
    bins = _FAMILIES * _LANES * 2 * NUM_THRESHOLDS
    return max(1, min(cells // (h * w), _EXACT_INT // padded_cells, _EXACT_INT // bins))


class _ChunkKernel:
    """All statistics of a chunk of S slices [S, H, W]: flow errors, flow warp, sums, AUC buckets.

    The three families (observed, occluded, flow-grounded) are stacked into [3, S, H, W] planes, so
    that each step is one operation for all three. Buffers and their views are made once per chunk
    size and reused by every chunk; on CPU a chunk is one slice, whose ~100 passes then stay in cache.
    """

    def __init__(self, slices: int, h: int, w: int, device: torch.device) -> None:
        f32 = {"dtype": torch.float32, "device": device}
        n = slices * h * w
        self.hp, self.wp = h + 2 * _PAD, w + 2 * _PAD
        padded = torch.zeros(slices, self.hp, self.wp, **f32)  # the border rings stay zero
        self.padded_origin = padded[:, _PAD:_PAD + h, _PAD:_PAD + w]
        # The padded image read at offsets 0, 1, wp and wp + 1 from a top-left corner's index.
        self.padded_corners = tuple(padded.flatten()[offset:] for offset in (0, 1, self.wp, self.wp + 1))
        self.grid = (torch.arange(w, **f32), torch.arange(h, **f32)[:, None])  # x (column), y (row)
        self.slice_start = torch.arange(slices, **f32)[:, None, None] * (self.hp * self.wp)  # in the flat chunk
        self.one = torch.tensor(1.0, **f32)
        # Per family: observed, occluded, flow-grounded.
        self.preds = torch.empty(_FAMILIES, slices, h, w, **f32)
        self.truths = torch.empty(_FAMILIES, slices, h, w, **f32)
        self.pred_planes, self.truth_planes = self.preds.unbind(), self.truths.unbind()
        # Scratch used in turn as the warp's int64 index, the products and the int32 AUC bins.
        work = torch.empty(4 * n, **f32)
        self.index, self.products = work.view(torch.int64)[:n], work[: 3 * n].view(_FAMILIES, slices, h, w)
        self.bins = work.view(torch.int32)[: 3 * n]
        # Each (family, slice) owns _LANES histograms of 200 bins; a cell counts into the copy of its
        # column modulo _LANES, so that neighbours rarely hit the same counter (bincount stalls on that).
        lane = torch.arange(w, device=device).remainder_(_LANES).float()
        slot = torch.arange(_FAMILIES * slices, **f32).view(_FAMILIES, slices, 1, 1)
        self.first_bin = (slot * _LANES + lane).mul_(2 * NUM_THRESHOLDS).sub_(1)  # -1: the bucket is ceil - 1
        self.num_bins = _FAMILIES * slices * _LANES * 2 * NUM_THRESHOLDS

    def __call__(self, t: dict[str, torch.Tensor], p: dict[str, torch.Tensor], out: _Outputs,
                 inputs: tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]) -> None:
        """Writes the statistics of the chunk (`t`, `p`) into `out`; `inputs` are the whole batch's, for errors."""
        preds, truths, (pred_obs, pred_occ, grounded), (true_obs, true_occ, all_truth) = (
            self.preds, self.truths, self.pred_planes, self.truth_planes)
        origin, flow = t["flow_origin_occupancy"], p["flow"]
        # Inputs are checked for NaN and inf through sums they feed, before the warp and the AUC
        # buckets, whose integer indices a NaN would corrupt. First the flows and the origin:
        self._epe_sums(t["flow"], flow, out=out.epe_sums)
        _check_finite(out.epe_sums.sum() + flow.sum() + origin.sum(), *inputs)
        _check_epe(out.epe_sums, flow)
        self._warp(origin, flow)  # into `grounded`
        # The flow-grounded prediction clip(pred obs + occ, 0, 1) * warped origin, and its truth.
        grounded.mul_(torch.add(p["observed_occupancy"], p["occluded_occupancy"], out=true_obs).clamp_(0, 1))
        torch.add(t["observed_occupancy"], t["occluded_occupancy"], out=all_truth).clamp_(0, 1)
        pred_obs.copy_(p["observed_occupancy"])
        pred_occ.copy_(p["occluded_occupancy"])
        true_obs.copy_(t["observed_occupancy"])
        true_occ.copy_(t["occluded_occupancy"])

        intersections, pred_sums, true_sums = out.iou_sums
        torch.sum(preds, (2, 3), out=pred_sums)
        torch.sum(truths, (2, 3), out=true_sums)
        _check_finite(pred_sums.sum() + true_sums.sum(), *inputs)  # then the occupancies
        torch.gt(truths[:2].amax((2, 3)), 0, out=out.has_occupancy)
        # Products in float32, as the reference's.
        torch.sum(torch.mul(preds, truths, out=self.products), (2, 3), out=intersections)

        # Keras' bucket max(ceil(clip(p, 0, 1) * 99) - 1, 0), built in float32 (exact: small integers).
        # Clipping to the smallest normal float instead of 0 makes the ceil at least 1, which folds the
        # max in; first_bin takes the 1 back.
        preds.clamp_(_TINY, 1).mul_(NUM_THRESHOLDS - 1).ceil_()
        preds.add_(truths.ne_(0), alpha=NUM_THRESHOLDS).add_(self.first_bin)  # + 100 where the truth is non-zero
        counts = torch.bincount(self.bins.copy_(preds.view(-1)), minlength=self.num_bins)
        torch.sum(counts.view(_FAMILIES, -1, _LANES, 2, NUM_THRESHOLDS), 2, out=out.histograms)

    @staticmethod
    def _epe_sums(true_flow: torch.Tensor, pred_flow: torch.Tensor, out: torch.Tensor) -> None:
        """`out` [S, 2] := sum of L2 flow errors over cells with non-zero true flow, and their number.

        True flow is sparse: candidates are the cells whose (dx, dy), read as one int64, has a set
        bit; the float test then drops -0.0.
        """
        s, h, w, _ = true_flow.shape
        cells = torch.nonzero(true_flow.view(torch.int64).view(-1)).view(-1)
        true_at = true_flow.view(-1, 2).index_select(0, cells)
        diff = true_at - pred_flow.reshape(-1, 2).index_select(0, cells)
        flow_exists = (true_at != 0).any(-1).double()
        # As the reference: the L2 norm of the float32 difference, masked by multiplication, so that
        # a NaN in the true flow reaches the finite check.
        epe = torch.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]).double() * flow_exists
        slot = cells // (h * w)
        out[:, 0] = torch.bincount(slot, weights=epe, minlength=s)
        out[:, 1] = torch.bincount(slot, weights=flow_exists, minlength=s)

    def _warp(self, origin: torch.Tensor, flow: torch.Tensor) -> None:
        """pred_planes[2] := `origin` [S,H,W] sampled bilinearly at (col + dx, row + dy), 0 outside the grid.

        Replays tensorflow_graphics' `sample` (integer pixels, zero border) of the twice zero-padded
        origin, i.e. tensorflow_addons' `interpolate_bilinear`, operation by operation.
        """
        (ax, ay), (x0, y0, warped) = self.truth_planes[:2], self.pred_planes
        self.padded_origin.copy_(origin)
        for axis, query, floor, size in ((0, ax, x0, self.wp), (1, ay, y0, self.hp)):
            torch.add(flow[..., axis], self.grid[axis], out=query).add_(self.one).add_(self.one)  # +1 per padding ring
            torch.floor(query, out=floor).clamp_(0, size - 2)
            query.sub_(floor).clamp_(0, 1)
        # Top-left corner in the flat padded chunk; exact: integers < 2**24.
        self.index.copy_(torch.add(x0, y0, alpha=self.wp, out=warped).add_(self.slice_start).view(-1))
        # Corners, into planes as they free up: the top row's, then the bottom row's.
        top_left, top_right, bottom_left, bottom_right = self.padded_corners

        def lerp_x(left: torch.Tensor, right: torch.Tensor, out_left: torch.Tensor,
                   out_right: torch.Tensor) -> torch.Tensor:
            left = torch.index_select(left, 0, self.index, out=out_left.view(-1)).view_as(out_left)
            right = torch.index_select(right, 0, self.index, out=out_right.view(-1)).view_as(out_right)
            return right.sub_(left).mul_(ax).add_(left)

        top = lerp_x(top_left, top_right, x0, y0)
        bottom = lerp_x(bottom_left, bottom_right, x0, warped)
        bottom.sub_(top).mul_(ay).add_(top)


def _interpolated_pr_auc(histograms: torch.Tensor) -> torch.Tensor:
    """Keras' `AUC.interpolate_pr_auc` of bucket counts [..., 2, T] (negatives, positives), in float64 -> [...]."""
    # Cells predicted positive at threshold i: those in buckets >= i (Keras' reverse cumsum).
    fp, tp = histograms.flip(-1).cumsum(-1).flip(-1).double().unbind(-2)
    p = tp + fp
    dtp = tp[..., :-1] - tp[..., 1:]
    dp = p[..., :-1] - p[..., 1:]
    slope = torch.where(dp > 0, dtp / dp, 0)
    intercept = tp[..., 1:] - slope * p[..., 1:]
    ratio = torch.where((p[..., :-1] > 0) & (p[..., 1:] > 0), p[..., :-1] / p[..., 1:], 1)
    positives = tp[..., :1]  # tp + fn, the same at every threshold
    increments = torch.where(positives > 0, slope * (dtp + intercept * torch.log(ratio)) / positives, 0)
    return increments.sum(-1)


def _finalize(stats: _Stats) -> torch.Tensor:
    """The 10 values of `NAMES`, float64 [..., 10], from statistics with leading dims [...]."""
    return _means(*_waypoint_values(stats))


def _waypoint_values(stats: _Stats) -> tuple[torch.Tensor, torch.Tensor]:
    """Each waypoint's value of the 7 `METRIC_NAMES`, float64 [..., 7, K] (0 where it does not count),
    and whether it counts, bool [..., 7, K], from statistics with leading dims [...]."""
    auc = _interpolated_pr_auc(stats.histograms)  # [..., K, F]
    intersection, pred_sum, true_sum = stats.iou_sums.unbind(-1)
    union = pred_sum + true_sum - intersection
    iou = torch.where(union != 0, intersection / union, 0)
    epe_sum, flow_cells = stats.epe_sums.unbind(-1)
    epe = torch.where(flow_cells > 0, epe_sum / flow_cells, 0)

    has = stats.has_occupancy > 0  # [..., K, 2]
    # Flow at waypoint k needs occupancy of one kind at k and at k-1; the present (k = -1) has both.
    has_before = torch.cat([torch.ones_like(has[..., :1, :]), has[..., :-1, :]], dim=-2)
    has_flow = (has & has_before).any(-1)
    obs, occ = has.unbind(-1)
    values = torch.stack([auc[..., 0], auc[..., 1], iou[..., 0], iou[..., 1], epe, auc[..., 2], iou[..., 2]], dim=-2)
    counted = torch.stack([obs, occ, obs, occ, has_flow, has_flow, has_flow], dim=-2)  # [..., 7, K]
    # Each waypoint's value is a float32 scalar in the reference.
    return values.float().double() * counted, counted


def _means(values: torch.Tensor, counted: torch.Tensor) -> torch.Tensor:
    """The 10 values of `NAMES` [..., 10] from `_waypoint_values`: the mean over the counted waypoints
    (a float32 scalar in the reference) and the counts of waypoints with observed, occluded occupancy
    and flow."""
    counts = counted.sum(-1).double()
    means = torch.where(counts > 0, values.sum(-1) / counts.clamp(min=1), 0).float().double()
    return torch.cat([means, counts[..., _COUNT_ROWS]], dim=-1)


def _to_dict(values: torch.Tensor) -> dict[str, float | int]:
    """Names the 10 values: 7 metrics, then 3 counts (ints)."""
    numbers = values.tolist()
    result: dict[str, float | int] = dict(zip(METRIC_NAMES, numbers[: len(METRIC_NAMES)]))
    result.update({name: int(round(count)) for name, count in zip(COUNT_NAMES, numbers[len(METRIC_NAMES):])})
    return result


def _device_of(*grids: Grids) -> torch.device:
    """The device of the first torch tensor among the inputs; CPU when all are numpy."""
    for mapping in grids:
        if isinstance(mapping, Mapping):
            for value in mapping.values():
                if isinstance(value, torch.Tensor):
                    return value.device
    return torch.device("cpu")


def _as_grids(
    grids: Grids, keys: dict[str, int], config: TaskConfig, role: str, device: torch.device,
    check_probabilities: bool = True,
) -> dict[str, torch.Tensor]:
    """Contiguous float32 tensors [B,K,H,W,C] on `device`, checked against the config (and occupancy in [0, 1]
    with `check_probabilities`); errors name the key."""
    if not isinstance(grids, Mapping):
        raise MetricsError(f"{role} must be a mapping with keys {sorted(keys)}, got {type(grids).__name__}"
                           f"{_grids_hint(grids, keys)}")
    out = {}
    for key, channels in keys.items():
        if key not in grids:
            raise MetricsError(f"{role}[{key!r}] is missing (need {sorted(keys)}){_grids_hint(grids, keys)}")
        dtype = getattr(grids[key], "dtype", None)
        if dtype is not None and (torch.is_complex(grids[key]) if isinstance(dtype, torch.dtype)
                                  else np.dtype(dtype).kind not in "biuf"):
            raise MetricsError(f"{role}[{key!r}] holds {dtype} values; occupancy and flow are real numbers")
        try:
            value = torch.as_tensor(grids[key], dtype=torch.float32, device=device)
        except (TypeError, ValueError, RuntimeError) as error:
            raise MetricsError(f"{role}[{key!r}] is not a numeric array: {error}") from error
        expected = (config.num_waypoints, config.grid_height_cells, config.grid_width_cells, channels)
        if tuple(value.shape[-4:]) != expected or value.dim() not in (4, 5):
            raise MetricsError(
                f"{role}[{key!r}] has shape {tuple(value.shape)}, expected [B,] {expected} for this config")
        value = value.reshape(-1, *expected).contiguous()
        # Flow is also read as one int64 per cell, which needs 8-byte alignment.
        out[key] = value.clone() if channels == 2 and value.storage_offset() % 2 else value
        if channels == 1 and check_probabilities:
            _check_probabilities(value, role, key)
    batches = {value.shape[0] for value in out.values()}
    if len(batches) > 1:
        raise MetricsError(f"{role} arrays disagree on the batch size: {sorted(batches)}")
    return out


def _grids_hint(grids: object, keys: dict[str, int]) -> str:
    """The way from `build_grids` output, when that is what came in."""
    try:
        from_build_grids = any(waypoint_key(key) in grids for key in keys)
    except TypeError:
        return ""
    return ": these are build_grids' keys, pass metrics.truth_from_grids(grids)" if from_build_grids else ""


def _check_probabilities(occupancy: torch.Tensor, role: str, key: str) -> None:
    """Raises when an occupancy grid holds values outside [0, 1] (NaN and inf are `_check_finite`'s to name)."""
    if occupancy.numel() == 0:
        return
    low, high = torch.aminmax(occupancy)
    if not (torch.isfinite(low) and torch.isfinite(high)):
        return
    if low < 0 or high > 1:
        what = ("these look like logits: apply a sigmoid first (inference.to_predictions does)" if role == "pred"
                else "occupancy is 0 or 1")
        raise MetricsError(f"{role}[{key!r}] holds values in [{low.item():.4g}, {high.item():.4g}], outside [0, 1]: "
                           f"{what}")


def _check_epe(epe_sums: torch.Tensor, flow: torch.Tensor) -> None:
    """Raises when finite but huge predicted flows overflow the float32 end-point errors (Waymo's reference
    would report an infinite EPE), rather than return an infinite metric."""
    if not bool(torch.isfinite(epe_sums).all()):
        raise MetricsError(f"pred['flow'] holds flows up to {flow.abs().max().item():.3g} cells, so large that "
                           f"their end-point error overflows float32 (the grid is {flow.shape[-2]} cells wide)")


def _check_finite(total: torch.Tensor, true: dict[str, torch.Tensor], pred: dict[str, torch.Tensor]) -> None:
    """Raises naming the first input with NaN or inf when `total`, a sum over all of them, is not finite.

    Finite values can overflow a sum too (huge flows), so a non-finite sum alone is no error.
    """
    if math.isfinite(total.item()):
        return
    for role, arrays in (("true", true), ("pred", pred)):
        for key, array in arrays.items():
            if not bool(torch.isfinite(array).all()):
                raise MetricsError(f"{role}[{key!r}] holds NaN or infinite values")
