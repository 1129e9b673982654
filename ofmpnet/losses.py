"""Training loss of OFMPNet (occupancy + flow + flow trace), with the original's defects fixed.

For model output [B, K, 4, H, W] (`features.OUTPUT_CHANNELS`) and `Targets` (Waymo's waypoint grids of
vehicles), the loss is

    lambda_O * (occ(observed) + occ(occluded)) + lambda_F * flow + lambda_W * trace
        + lambda_I * iou(observed) + lambda_T * iou(trace)

- occ: per-cell sigmoid focal loss (alpha, gamma) plus binary cross-entropy, averaged over cells and
  waypoints, as the original code (core/losses/loss.py:204-223; the paper says cross-entropy);
- flow: per waypoint k, the L1 error (|dx| + |dy|) averaged over the cells with non-zero true flow
  (the original divided by half their number, doubling the loss), times a time weight w_k; averaged
  over waypoints. `time_weighting="linear"` is the time-weighted loss of the paper's Swin-T-WL row:
  w_k = k (1-based, the original's k + 1 from 0, loss.py:162), normalised to mean 1; "none" gives w_k = 1.
  configs/womd.yaml puts the factors that these two changes take out (x2, x4.5) into the weights;
- trace: the true flow-origin occupancy warped by the predicted flow, times the predicted occupancy of
  all vehicles (clip(sigmoid(observed) + sigmoid(occluded), 0, 1), as the metrics do), against the true
  occupancy of all vehicles, binary cross-entropy averaged over cells and waypoints. The prediction is
  used on both sides of the product (the original used the true occupancy, so only the flow learned).
  `trace="per_waypoint"` (the default) warps each waypoint's true origin, the occupancy one waypoint
  earlier, as Waymo's flow-grounded metric and the original code do; `trace="recursive"` is the paper's
  recursion W_k = F_k o W_{k-1} from W_0 = the current occupancy, so that errors of earlier flows carry;
- iou (beyond the paper, off by default): 1 - the metrics' soft IoU of the predicted observed occupancy,
  and of the trace's flow-grounded occupancy, each over the batch per waypoint, averaged over the
  waypoints where prediction or truth is non-empty. The cross-entropies are minimised by calibrated, and
  so blurred, probabilities where a vehicle's place is uncertain; soft IoU rewards committing to one
  place. Under DDP (`over_ranks`, as training passes it) the intersections and unions are summed over the
  ranks first, so that every rank's IoU is the global batch's.

Everything is computed in float32 (autocast off) and stays finite for empty scenes: no flow cells,
no occupancy.
"""

from __future__ import annotations

import dataclasses
import warnings

import torch
import torch.distributed as dist
import torch.nn.functional as F

from ofmpnet.samples import Targets
from ofmpnet.task import check_fields, one_of, within

_EPS = 1e-6  # probability clamp of the trace cross-entropy
TRACE_MODES = ("per_waypoint", "recursive")
TIME_WEIGHTINGS = ("linear", "none")


@dataclasses.dataclass(frozen=True)
class LossConfig:
    """Weights of the loss terms (the paper's lambdas) and the focal loss's parameters.

    Bounds: weights in [0, 10^6] (the paper rows use up to 1000), focal alpha in [0, 1], gamma in [0, 10].
    """

    observed_weight: float = within(0, 1e6, default=1000.0)
    occluded_weight: float = within(0, 1e6, default=1000.0)
    flow_weight: float = within(0, 1e6, default=1.0)
    trace_weight: float = within(0, 1e6, default=1000.0)
    observed_iou_weight: float = within(0, 1e6, default=0.0)
    trace_iou_weight: float = within(0, 1e6, default=0.0)
    focal_alpha: float = within(0, 1, default=0.25)
    focal_gamma: float = within(0, 10, default=2.0)
    # "linear" (the Swin-T-WL row's time weights) or "none"
    time_weighting: str = one_of(TIME_WEIGHTINGS, default="linear")
    # "per_waypoint" (Waymo's metric warps so) or "recursive" (the paper's formula)
    trace: str = one_of(TRACE_MODES, default="per_waypoint")

    def __post_init__(self) -> None:
        check_fields(self)

    def time_weights(self, num_waypoints: int, device: torch.device | None = None) -> torch.Tensor:
        """[K] weights of the flow loss per waypoint, mean 1."""
        if self.time_weighting == "none":
            return torch.ones(num_waypoints, device=device)
        weights = torch.arange(1, num_waypoints + 1, dtype=torch.float32, device=device)
        return weights / weights.mean()


def focal_bce(logits: torch.Tensor, target: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Per-cell sigmoid focal loss (Lin et al.) plus binary cross-entropy, from logits."""
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p = torch.sigmoid(logits)
    p_true = p * target + (1 - p) * (1 - target)
    alpha_true = alpha * target + (1 - alpha) * (1 - target)
    return (alpha_true * (1 - p_true) ** gamma + 1) * bce


def flow_cell_counts(true_flow: torch.Tensor) -> torch.Tensor:
    """[K] float32: cells with non-zero true flow per waypoint, over the batch of [B, K, 2, H, W]."""
    return (true_flow != 0).any(dim=2).sum(dim=(0, 2, 3)).float()


def masked_flow_l1(pred: torch.Tensor, true: torch.Tensor, time_weights: torch.Tensor,
                   cell_counts: torch.Tensor | None = None) -> torch.Tensor:
    """pred, true [B, K, 2, H, W] -> mean over waypoints of w_k x (mean L1 over waypoint k's cells with
    non-zero true flow); a waypoint without such cells adds 0. `cell_counts` [K] replaces the batch's own
    counts: DDP passes the global counts divided by the world size, so that the ranks' mean gradient is
    that of one process holding the whole global batch."""
    exists = (true != 0).any(dim=2)  # [B, K, H, W]
    error = ((pred - true).abs().sum(dim=2) * exists).sum(dim=(0, 2, 3))  # [K]
    count = flow_cell_counts(true) if cell_counts is None else cell_counts
    return (time_weights * error / count.clamp(min=1)).mean()


def warp(image: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Backward warp: out[y, x] = image at (x + dx, y + dy), bilinear, zero outside; differentiable in
    both. image [N, C, H, W], flow [N, 2, H, W] in cells (dx along width, dy along height)."""
    _, _, h, w = image.shape
    rows, cols = torch.meshgrid(
        torch.arange(h, device=flow.device, dtype=flow.dtype), torch.arange(w, device=flow.device, dtype=flow.dtype),
        indexing="ij",
    )
    x = (cols + flow[:, 0]) * (2.0 / max(w - 1, 1)) - 1.0
    y = (rows + flow[:, 1]) * (2.0 / max(h - 1, 1)) - 1.0
    return F.grid_sample(image, torch.stack([x, y], dim=-1), mode="bilinear", padding_mode="zeros", align_corners=True)


def grounded_occupancy(observed: torch.Tensor, occluded: torch.Tensor, origin: torch.Tensor,
                       flow: torch.Tensor) -> torch.Tensor:
    """The metrics' flow-grounded occupancy [B, K, H, W]: clip(observed + occluded, 0, 1) (probabilities
    [B, K, H, W]) times the flow-origin occupancy `origin` [B, K, H, W] backward-warped by `flow`
    [B, K, 2, H, W]."""
    occupancy = torch.clamp(observed + occluded, 0, 1)
    warped = warp(origin.flatten(0, 1)[:, None], flow.flatten(0, 1))[:, 0]
    return occupancy * warped.unflatten(0, occupancy.shape[:2])


def recursive_trace(start: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """The paper's flow trace: W_k = F_k o W_{k-1} (backward warp by waypoint k's flow), W_0 = `start`
    [B, H, W]; flow [B, K, 2, H, W] -> [W_1, ..., W_K] as [B, K, H, W]."""
    traces = []
    trace = start[:, None]
    for k in range(flow.shape[1]):
        trace = warp(trace, flow[:, k])
        traces.append(trace[:, 0])
    return torch.stack(traces, dim=1)


def flow_grounded(
    output: torch.Tensor, targets: Targets, trace: str = "per_waypoint"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The predicted flow-grounded occupancy and the true occupancy of all vehicles, both [B, K, H, W].
    `trace` (`LossConfig.trace`): "per_waypoint" is `grounded_occupancy` of the output against each
    waypoint's true flow origin; "recursive" grounds it on `recursive_trace` from the current occupancy
    (waypoint 1's flow origin)."""
    observed, occluded, flow = torch.sigmoid(output[:, :, 0]), torch.sigmoid(output[:, :, 1]), output[:, :, 2:]
    if trace == "recursive":
        predicted = torch.clamp(observed + occluded, 0, 1) * recursive_trace(targets.flow_origin[:, 0], flow)
    else:
        predicted = grounded_occupancy(observed, occluded, targets.flow_origin, flow)
    return predicted, torch.clamp(targets.observed + targets.occluded, 0, 1)


def trace_bce(output: torch.Tensor, targets: Targets, trace: str = "per_waypoint") -> torch.Tensor:
    """Flow-trace loss: BCE of the flow-grounded occupancy (`flow_grounded`'s `trace`) against the true
    occupancy of all vehicles, mean over cells and waypoints."""
    p, truth = flow_grounded(output, targets, trace)
    p = p.clamp(_EPS, 1 - _EPS)
    return -(truth * torch.log(p) + (1 - truth) * torch.log1p(-p)).mean()


def soft_iou_loss(p: torch.Tensor, truth: torch.Tensor, over_ranks: bool = False) -> torch.Tensor:
    """1 - soft IoU (sum p t / sum (p + t - p t)) of probabilities p against truth [B, K, H, W], over the
    batch per waypoint, averaged over the waypoints with a non-empty union (0 if there is none).

    `over_ranks`, where torch.distributed is initialised with more than one rank: over the global batch of
    all ranks, the intersections and unions summed over the ranks by an autograd-aware all-reduce, so every
    rank returns the same global value. Its backward sums the ranks' gradients of that value, and DDP's
    average over ranks divides the sum back: the ranks' mean gradient is that of one process holding the
    global batch, with no further scaling."""
    intersection = (p * truth).sum(dim=(0, 2, 3))
    union = p.sum(dim=(0, 2, 3)) + truth.sum(dim=(0, 2, 3)) - intersection
    if over_ranks and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        from torch.distributed.nn.functional import all_reduce

        with warnings.catch_warnings():  # torch 2.13 deprecates it for a private module
            warnings.filterwarnings("ignore", message=".*all_reduce is deprecated", category=FutureWarning)
            intersection, union = all_reduce(torch.stack([intersection, union])).unbind()
    counted = union > 0
    iou = intersection / union.clamp(min=_EPS)
    return ((1 - iou) * counted).sum() / counted.sum().clamp(min=1)


class OccupancyFlowLoss(torch.nn.Module):
    """`loss(output [B, K, 4, H, W], targets) -> dict` of the weighted terms "observed", "occluded",
    "flow", "trace", those IoU terms whose weight is not zero ("observed_iou", "trace_iou"), and their sum
    "total" (each a scalar tensor). Under DDP, training passes the global batch's `flow_cells` and
    `over_ranks=True`, so that the ranks' mean gradient is that of one process holding the global batch
    (the means over cells need every rank to hold the same number of scenes, as the planned DDP epochs do)."""

    def __init__(self, config: LossConfig | None = None) -> None:
        super().__init__()
        self.config = config or LossConfig()

    def forward(self, output: torch.Tensor, targets: Targets, flow_cells: torch.Tensor | None = None,
                over_ranks: bool = False) -> dict[str, torch.Tensor]:
        """`flow_cells`: the `cell_counts` of `masked_flow_l1`; `over_ranks`: that of `soft_iou_loss` (a
        collective: every rank must call with it together)."""
        c = self.config
        with torch.autocast(output.device.type, enabled=False):
            output = output.float()
            terms = {
                "observed": c.observed_weight * focal_bce(
                    output[:, :, 0], targets.observed, c.focal_alpha, c.focal_gamma
                ).mean(),
                "occluded": c.occluded_weight * focal_bce(
                    output[:, :, 1], targets.occluded, c.focal_alpha, c.focal_gamma
                ).mean(),
                "flow": c.flow_weight * masked_flow_l1(
                    output[:, :, 2:], targets.flow, c.time_weights(output.shape[1], output.device), flow_cells
                ),
                "trace": c.trace_weight * trace_bce(output, targets, c.trace),
            }
            if c.observed_iou_weight:
                terms["observed_iou"] = c.observed_iou_weight * soft_iou_loss(
                    torch.sigmoid(output[:, :, 0]), targets.observed, over_ranks
                )
            if c.trace_iou_weight:
                terms["trace_iou"] = c.trace_iou_weight * soft_iou_loss(*flow_grounded(output, targets), over_ranks)
        terms["total"] = sum(terms.values())
        return terms
