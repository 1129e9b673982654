"""The metrics' kernel, functional: per-scene, per-waypoint sufficient statistics of a batch (`Stats`), from
which every metric is a function (`ofmpnet.metrics.definitions`), and which sum over scenes and processes.

Every float32 operation that decides a cell's value (clipping, the AUC bucket, the bilinear flow warp) is
the reference's, in its order, so the AUC bucket counts are the reference's integers. Sums differ only in
rounding: per slice in float32 (torch's pairwise sums, as accurate as TF's), flow errors and everything
across slices in float64. True flow is sparse, so the flow error is computed on the cells that have one;
everything else is dense.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple

import numpy as np
import torch

from ofmpnet.errors import MetricsError
from ofmpnet.metrics.inputs import PRED_KEYS, TRUE_KEYS, GridMapping, as_grids, check_epe, check_finite, device_of
from ofmpnet.task import TaskConfig

NUM_THRESHOLDS = 100  # Keras' thresholds: -eps, 1/99, ..., 98/99, 1 + eps
FAMILIES = 3  # occupancy scored by AUC and IoU: observed, occluded, flow-grounded
_PAD = 2  # zero rings around the flow origin: one from the metrics module, one from `sample`
_LANES = 8  # histogram copies per slice, see `_ChunkKernel.__init__`
_TINY = float(np.finfo(np.float32).tiny)
_EXACT_INT = 2**24  # float32 holds every integer below this
# Cells per chunk of slices: one slice on CPU (its ~100 passes stay in cache), many on accelerators.
_CHUNK_CELLS = {"cpu": 2**16, "accelerator": 2**22}

# A statistic of a metric's own that the kernel does not hold: from the checked truth and prediction
# (float32 [B, K, H, W, C] under the keys of TRUE_KEYS and PRED_KEYS) to sums [B, K, ...] that add up over
# scenes (the mean of a metric over scenes, or its pooled value, comes from sums).
Statistic = Callable[[Mapping[str, torch.Tensor], Mapping[str, torch.Tensor]], torch.Tensor]


class Stats(NamedTuple):
    """Sufficient statistics per scene and waypoint; leading dims [...] are scenes (none once pooled).

    F = 3 families: observed, occluded and flow-grounded occupancy.
    """

    histograms: torch.Tensor  # int64 [..., K, F, 2, 100]: cells per (truth zero / non-zero, AUC bucket)
    iou_sums: torch.Tensor  # float64 [..., K, F, 3]: sum(pred * true), sum(pred), sum(true)
    epe_sums: torch.Tensor  # float64 [..., K, 2]: sum of end-point errors, cells with true flow
    has_occupancy: torch.Tensor  # int64 [..., K, 2]: scenes with true observed / occluded occupancy
    extra: dict[str, torch.Tensor]  # float64 [..., K, ...]: the `Statistic`s asked for, by name

    def pool(self) -> Stats:
        """Sums over the leading (scene) axis: the statistics of one reference call on the batch."""
        return Stats(*(field.sum(0) for field in self[:4]), {name: value.sum(0) for name, value in self.extra.items()})


def interpolated_pr_auc(histograms: torch.Tensor) -> torch.Tensor:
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


@torch.no_grad()
def waypoint_stats(true: GridMapping, pred: GridMapping, config: TaskConfig, check_probabilities: bool = True,
                   statistics: Mapping[str, Statistic] | None = None) -> Stats:
    """Per-scene, per-waypoint statistics of every metric, with leading dims [B], and the named `statistics`
    of metrics of one's own.

    `_ChunkKernel`s do the work chunk by chunk of (scene, waypoint) slices, writing into family-major
    outputs here.
    """
    device = device_of(pred, true)
    t = as_grids(true, TRUE_KEYS, config, "true", device, check_probabilities)
    p = as_grids(pred, PRED_KEYS, config, "pred", device, check_probabilities)
    b, k, h, w = t["observed_occupancy"].shape[:4]
    if p["observed_occupancy"].shape[0] != b:
        raise MetricsError(f"true has {b} scene(s) but pred has {p['observed_occupancy'].shape[0]}")
    extra = {name: statistic(t, p).double() for name, statistic in (statistics or {}).items()}
    n = b * k
    # Slices: [B*K, H, W] occupancy, [B*K, H, W, 2] flow.
    t = {key: value.reshape(n, h, w, -1).squeeze(-1) for key, value in t.items()}
    p = {key: value.reshape(n, h, w, -1).squeeze(-1) for key, value in p.items()}
    out = _Outputs(
        histograms=torch.empty(FAMILIES, n, 2, NUM_THRESHOLDS, dtype=torch.int64, device=device),
        iou_sums=torch.empty(3, FAMILIES, n, device=device),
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
    return Stats(*(field.reshape(b, k, *field.shape[1:]) for field in fields), extra)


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
    bins = FAMILIES * _LANES * 2 * NUM_THRESHOLDS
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
        self.preds = torch.empty(FAMILIES, slices, h, w, **f32)
        self.truths = torch.empty(FAMILIES, slices, h, w, **f32)
        self.pred_planes, self.truth_planes = self.preds.unbind(), self.truths.unbind()
        # Scratch used in turn as the warp's int64 index, the products and the int32 AUC bins.
        work = torch.empty(4 * n, **f32)
        self.index, self.products = work.view(torch.int64)[:n], work[: 3 * n].view(FAMILIES, slices, h, w)
        self.bins = work.view(torch.int32)[: 3 * n]
        # Each (family, slice) owns _LANES histograms of 200 bins; a cell counts into the copy of its
        # column modulo _LANES, so that neighbours rarely hit the same counter (bincount stalls on that).
        lane = torch.arange(w, device=device).remainder_(_LANES).float()
        slot = torch.arange(FAMILIES * slices, **f32).view(FAMILIES, slices, 1, 1)
        self.first_bin = (slot * _LANES + lane).mul_(2 * NUM_THRESHOLDS).sub_(1)  # -1: the bucket is ceil - 1
        self.num_bins = FAMILIES * slices * _LANES * 2 * NUM_THRESHOLDS

    def __call__(self, t: dict[str, torch.Tensor], p: dict[str, torch.Tensor], out: _Outputs,
                 inputs: tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]) -> None:
        """Writes the statistics of the chunk (`t`, `p`) into `out`; `inputs` are the whole batch's, for errors."""
        preds, truths, (pred_obs, pred_occ, grounded), (true_obs, true_occ, all_truth) = (
            self.preds, self.truths, self.pred_planes, self.truth_planes)
        origin, flow = t["flow_origin_occupancy"], p["flow"]
        # Inputs are checked for NaN and inf through sums they feed, before the warp and the AUC
        # buckets, whose integer indices a NaN would corrupt. First the flows and the origin:
        self._epe_sums(t["flow"], flow, out=out.epe_sums)
        check_finite(out.epe_sums.sum() + flow.sum() + origin.sum(), *inputs)
        check_epe(out.epe_sums, flow)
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
        check_finite(pred_sums.sum() + true_sums.sum(), *inputs)  # then the occupancies
        torch.gt(truths[:2].amax((2, 3)), 0, out=out.has_occupancy)
        # Products in float32, as the reference's.
        torch.sum(torch.mul(preds, truths, out=self.products), (2, 3), out=intersections)

        # Keras' bucket max(ceil(clip(p, 0, 1) * 99) - 1, 0), built in float32 (exact: small integers).
        # Clipping to the smallest normal float instead of 0 makes the ceil at least 1, which folds the
        # max in; first_bin takes the 1 back.
        preds.clamp_(_TINY, 1).mul_(NUM_THRESHOLDS - 1).ceil_()
        preds.add_(truths.ne_(0), alpha=NUM_THRESHOLDS).add_(self.first_bin)  # + 100 where the truth is non-zero
        counts = torch.bincount(self.bins.copy_(preds.view(-1)), minlength=self.num_bins)
        torch.sum(counts.view(FAMILIES, -1, _LANES, 2, NUM_THRESHOLDS), 2, out=out.histograms)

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
