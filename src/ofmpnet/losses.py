"""Training loss of OFMPNet (occupancy + flow + flow trace), with the original's defects fixed.

For model output [B, K, 4, H, W] (`model_inputs.OUTPUT_CHANNELS`) and `Targets` (Waymo's waypoint grids of
vehicles), the loss is

    lambda_O * (occ(observed) + occ(occluded)) + lambda_F * flow + lambda_W * trace
        + lambda_I * iou(observed) + lambda_T * iou(trace)

For a model of several `output_classes` (output [B, K, 4 C, H, W], class-major) and Targets of as many
classes, each term is that sum over the classes, each class's computed as the vehicles' above (on its own
grids: "all vehicles" below reads "all agents of the class"), as the paper sums over "K: all classes"
(ofmpnet.tex:284-288).

- occ: `occupancy_loss="focal_bce"` (the default), per-cell sigmoid focal loss (alpha, gamma) plus binary
  cross-entropy, as the original code (core/losses/loss.py:204-223); "bce", the binary cross-entropy
  alone, as the paper writes (ofmpnet.tex:253-257). Averaged over cells and waypoints;
- flow: the L1 error (|dx| + |dy|) per cell, weighted by a mask and by a time weight w_k. The mask
  (`flow_mask`): "true_flow" (the default), the cells with non-zero true flow, as the original code
  (loss.py:306-317); "true_occupancy", the true occupancy of all vehicles (observed + occluded, clipped to
  1), as the paper writes (ofmpnet.tex:267-270: the weight coefficient O_k), which also counts standing
  vehicles, whose true flow is 0. The average (`flow_average`): "masked_cells" (the default), per
  waypoint over the masked cells (the original divided by half their number, doubling the loss), then
  over waypoints; "grid", over all cells, waypoints and scenes, the paper's 1/(H W T_f) (ofmpnet.tex:
  284-288). `time_weighting="linear"` is the time-weighted loss of the paper's Swin-T-WL row:
  w_k = k (1-based, the original's k + 1 from 0, loss.py:162), normalised to mean 1; "none" gives w_k = 1.
  the built-in config womd puts the factors that the fixes take out (x2, x4.5) into the weights;
- trace: the true flow-origin occupancy warped by the predicted flow, times the predicted occupancy of
  all vehicles (clip(sigmoid(observed) + sigmoid(occluded), 0, 1), as the metrics do), against the true
  occupancy of all vehicles, binary cross-entropy averaged over cells and waypoints. The prediction is
  used on both sides of the product (the original used the true occupancy, so only the flow learned).
  `trace="per_waypoint"` (the default) warps each waypoint's true origin, the occupancy one waypoint
  earlier, as Waymo's flow-grounded metric and the original code do; `trace="recursive"` is the paper's
  recursion W_k = F_k o W_{k-1} from W_0 = the current occupancy, so that errors of earlier flows carry;
- iou (beyond the paper, off by default): 1 - the metrics' soft IoU of the predicted observed occupancy,
  and of the trace's flow-grounded occupancy, each over the batch per waypoint, averaged over the
  waypoints where prediction or truth is non-empty; the trace's grounding follows `trace`, as the trace
  term's does. The cross-entropies are minimised by calibrated, and
  so blurred, probabilities where a vehicle's place is uncertain; soft IoU rewards committing to one
  place. Under DDP (`over_ranks`, as training passes it) the intersections and unions are summed over the
  ranks first, so that every rank's IoU is the global batch's.

Under DDP the means over cells are the global batch's when every rank holds as many scenes, except the
flow's mean over masked cells, whose count differs between ranks: the flow term takes the global count per
waypoint through `ClassBatch.global_sum` (divided by the world size, see `masked_flow_l1`). The "grid" average
divides by a number of cells that is the same on every rank, so it needs no global count.

Everything is computed in float32 (autocast off) and stays finite for empty scenes: no flow cells,
no occupancy.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Callable

import torch
import torch.nn.functional as F

from ofmpnet.distributed import rank_and_world_size
from ofmpnet.errors import ConfigError
from ofmpnet.model_inputs import OUTPUT_CHANNELS, class_output
from ofmpnet.registry import Registry
from ofmpnet.samples import Targets
from ofmpnet.task import FieldError, check_fields, one_of, within

_EPS = 1e-6  # probability clamp of the trace cross-entropy
TRACE_MODES = ("per_waypoint", "recursive")
TIME_WEIGHTINGS = ("linear", "none")
OCCUPANCY_LOSSES = ("focal_bce", "bce")
FLOW_MASKS = ("true_flow", "true_occupancy")
FLOW_AVERAGES = ("masked_cells", "grid")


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
    # s of the trace's cross-entropy: log(p + s) and log(1 - p + s) (`trace_bce`); 0: log(p) clamped at 1e-6
    trace_smoothing: float = within(0, 0.5, default=0.0)
    focal_alpha: float = within(0, 1, default=0.25)
    focal_gamma: float = within(0, 10, default=2.0)
    # "linear" (the Swin-T-WL row's time weights) or "none"
    time_weighting: str = one_of(TIME_WEIGHTINGS, default="linear")
    # "per_waypoint" (Waymo's metric warps so) or "recursive" (the paper's formula)
    trace: str = one_of(TRACE_MODES, default="per_waypoint")
    # "focal_bce" (the original code's; alpha and gamma apply) or "bce" (the paper's text)
    occupancy_loss: str = one_of(OCCUPANCY_LOSSES, default="focal_bce")
    # the flow L1's cell weights: "true_flow" (non-zero true flow, the code's) or "true_occupancy" (the paper's O_t)
    flow_mask: str = one_of(FLOW_MASKS, default="true_flow")
    # "masked_cells" (mean over the masked cells per waypoint, the code's) or "grid" (the paper's 1/(H W T_f))
    flow_average: str = one_of(FLOW_AVERAGES, default="masked_cells")
    # the weights of registered terms of one's own (`LOSS_TERMS.register`), by name; 0 where not given
    term_weights: dict[str, float] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        check_fields(self)
        for name, weight in self.term_weights.items():
            if name not in LOSS_TERMS or LOSS_TERMS[name].weight_field is not None:
                own = [term.key for term in LOSS_TERMS if term.weight_field is None]
                raise FieldError(f"term_weights.{name}", f"a registered loss term of one's own "
                                 f"({', '.join(own) or 'none is registered'})", name)
            if not isinstance(weight, (int, float)) or isinstance(weight, bool) or not 0 <= weight <= 1e6:
                raise FieldError(f"term_weights.{name}", "a number in [0, 1e6]", weight)

    def weight(self, term: LossTerm) -> float:
        """The weight of `term`: its field (the built-in terms'), else its entry in `term_weights`."""
        if term.weight_field is not None:
            return getattr(self, term.weight_field)
        return float(self.term_weights.get(term.key, 0.0))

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


def occupancy_xe(logits: torch.Tensor, target: torch.Tensor, config: LossConfig) -> torch.Tensor:
    """The occupancy term's per-cell loss (`config.occupancy_loss`) averaged over all cells and waypoints."""
    if config.occupancy_loss == "bce":
        return F.binary_cross_entropy_with_logits(logits, target)
    return focal_bce(logits, target, config.focal_alpha, config.focal_gamma).mean()


def flow_mask(targets: Targets, mode: str = "true_flow") -> torch.Tensor:
    """[B, K, H, W] float32 cell weights of the flow L1 (`LossConfig.flow_mask`): "true_flow", 1 where the
    true flow is non-zero; "true_occupancy", the true occupancy of all vehicles, clip(observed + occluded,
    0, 1)."""
    if mode == "true_occupancy":
        return torch.clamp(targets.observed + targets.occluded, 0, 1).float()
    return (targets.flow != 0).any(dim=2).float()


def masked_flow_l1(pred: torch.Tensor, true: torch.Tensor, time_weights: torch.Tensor,
                   cell_counts: torch.Tensor | None = None, mask: torch.Tensor | None = None) -> torch.Tensor:
    """pred, true [B, K, 2, H, W] -> mean over waypoints of w_k x (mean L1 over waypoint k's masked cells);
    a waypoint without such cells adds 0. `mask` [B, K, H, W] (`flow_mask`): the cells' weights, by default
    those with non-zero true flow. `cell_counts` [K] replaces the batch's own sums of the mask: DDP passes
    the global sums divided by the world size, so that the ranks' mean gradient is that of one process
    holding the whole global batch."""
    if mask is None:
        mask = (true != 0).any(dim=2).float()
    error = ((pred - true).abs().sum(dim=2) * mask).sum(dim=(0, 2, 3))  # [K]
    count = mask.sum(dim=(0, 2, 3)) if cell_counts is None else cell_counts
    return (time_weights * error / count.clamp(min=1)).mean()


def grid_flow_l1(pred: torch.Tensor, true: torch.Tensor, time_weights: torch.Tensor,
                 mask: torch.Tensor) -> torch.Tensor:
    """pred, true [B, K, 2, H, W] -> the mean over scenes, waypoints and all H x W cells of w_k x mask x L1:
    the paper's normalisation 1/(H W T_f) (ofmpnet.tex:284-288), averaged over the batch."""
    error = (pred - true).abs().sum(dim=2) * mask  # [B, K, H, W]
    return (time_weights[:, None, None] * error).mean()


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


def _itself(value: torch.Tensor) -> torch.Tensor:
    return value


def trace_bce(predicted: torch.Tensor, truth: torch.Tensor, smoothing: float = 0.0) -> torch.Tensor:
    """Flow-trace loss: BCE of the flow-grounded occupancy against the true occupancy of all vehicles
    (`flow_grounded`'s pair), mean over cells and waypoints.

    `smoothing` s > 0 takes -(t log(p + s) + (1 - t) log(1 - p + s)), still least at p = t for a binary
    truth t. Without it (p clamped at 1e-6; the original's form, which clamps at 1e-7, OFMPNet
    core/losses/loss.py:270), the trace's gradient
    is explosive: where a true vehicle cell samples the warped origin just inside a box's edge, p is about
    the distance t to the edge and d(-log p)/d flow about 1/t. On a demo batch at init (4 scenes,
    `tools/trace_sensitivity.py`) ten cells of 524,288 hold 93% of the squared norm of the trace's gradient
    in the flow, and moving the flow by 1e-4 cells changes that gradient by 19%; with s = 0.01, 45% and
    0.8%. Six training steps on 1 thread and on 2 then end 0.19 of the weights' movement apart, with
    s = 0.01 1.3e-5 (docs/demo.md, "Float rounding and the trace term")."""
    if smoothing > 0:
        p = predicted.clamp(0, 1)
        return -(truth * torch.log(p + smoothing) + (1 - truth) * torch.log1p(smoothing - p)).mean()
    p = predicted.clamp(_EPS, 1 - _EPS)
    return -(truth * torch.log(p) + (1 - truth) * torch.log1p(-p)).mean()


def soft_iou_loss(p: torch.Tensor, truth: torch.Tensor, global_sum: Callable[[torch.Tensor], torch.Tensor] = _itself
                  ) -> torch.Tensor:
    """1 - soft IoU (sum p t / sum (p + t - p t)) of probabilities p against truth [B, K, H, W], over the
    batch per waypoint, averaged over the waypoints with a non-empty union (0 if there is none).

    `global_sum` (`ClassBatch.global_sum` under DDP) sums the intersections and unions over the ranks, so
    that every rank's IoU is the global batch's."""
    intersection = (p * truth).sum(dim=(0, 2, 3))
    union = p.sum(dim=(0, 2, 3)) + truth.sum(dim=(0, 2, 3)) - intersection
    intersection, union = global_sum(torch.stack([intersection, union])).unbind()
    counted = union > 0
    iou = intersection / union.clamp(min=_EPS)
    return ((1 - iou) * counted).sum() / counted.sum().clamp(min=1)


class ClassBatch:
    """What a loss term sees of one class: its output [B, K, 4, H, W] (float32, logits of observed and occluded
    occupancy, then flow), its `Targets`, the `LossConfig`, `grounded`, `flow_grounded`'s pair (predicted
    flow-grounded occupancy, true occupancy of all vehicles) computed once for every term, and `global_sum`,
    the one DDP reduction of every term."""

    def __init__(self, output: torch.Tensor, targets: Targets, config: LossConfig, over_ranks: bool) -> None:
        self.output, self.targets, self.config = output, targets, config
        self.world_size = rank_and_world_size()[1] if over_ranks else 1
        # Built first, before any term: the order of the graph's branches fixes the order in which backward
        # sums their gradients, and so the gradients' last bits (the trace term amplifies such differences).
        self.grounded = flow_grounded(output, targets, config.trace)

    def global_sum(self, value: torch.Tensor) -> torch.Tensor:
        """`value` summed over the ranks under DDP (`over_ranks` with more than one rank), else itself.

        A sum in a term's numerator or denominator, so that every rank's term is the global batch's. The sum
        is autograd-aware: its backward sums the ranks' gradients of that value, and DDP's average over
        ranks divides the sum back, so the ranks' mean gradient is that of one process holding the global
        batch. A collective: every rank calls it together (as every rank computes the same terms)."""
        if self.world_size == 1:
            return value
        from torch.distributed.nn.functional import all_reduce

        with warnings.catch_warnings():  # torch 2.13 deprecates it for a private module
            warnings.filterwarnings("ignore", message=".*all_reduce is deprecated", category=FutureWarning)
            return all_reduce(value)


@dataclasses.dataclass(frozen=True)
class LossTerm:
    """A term of the loss: its `key` in the loss's dict (and in the logs), the `LossConfig` field of its weight
    (None for a term of one's own: its weight is `LossConfig.term_weights[key]`), and its unweighted value,
    summed over classes by the loss. A term that sums over cells or scenes takes the sums through
    `ClassBatch.global_sum`. `always`: computed (and logged) at weight 0 too; else only where its weight is
    not zero."""

    key: str
    value: Callable[[ClassBatch], torch.Tensor]
    weight_field: str | None = None
    always: bool = False


def _flow_term(batch: ClassBatch) -> torch.Tensor:
    c, output, targets = batch.config, batch.output, batch.targets
    weights, mask = c.time_weights(output.shape[1], output.device), flow_mask(targets, c.flow_mask)
    if c.flow_average == "grid":  # divided by a number of cells that is the same on every rank
        return grid_flow_l1(output[:, :, 2:], targets.flow, weights, mask)
    # The global batch's masked cells per waypoint, divided by the world size (see `masked_flow_l1`).
    cells = batch.global_sum(mask.sum(dim=(0, 2, 3))) / batch.world_size if batch.world_size > 1 else None
    return masked_flow_l1(output[:, :, 2:], targets.flow, weights, cells, mask)


# The loss terms in order: the paper's four (ofmpnet.tex:284-288), the soft-IoU terms beyond it, then those
# registered (`LOSS_TERMS.register`); "total" is the loss's own key.
LOSS_TERMS: Registry[LossTerm] = Registry((
    LossTerm("observed", lambda b: occupancy_xe(b.output[:, :, 0], b.targets.observed, b.config), "observed_weight",
             always=True),
    LossTerm("occluded", lambda b: occupancy_xe(b.output[:, :, 1], b.targets.occluded, b.config), "occluded_weight",
             always=True),
    LossTerm("flow", _flow_term, "flow_weight", always=True),
    LossTerm("trace", lambda b: trace_bce(*b.grounded, b.config.trace_smoothing), "trace_weight", always=True),
    LossTerm("observed_iou", lambda b: soft_iou_loss(torch.sigmoid(b.output[:, :, 0]), b.targets.observed,
                                                     b.global_sum), "observed_iou_weight"),
    LossTerm("trace_iou", lambda b: soft_iou_loss(*b.grounded, b.global_sum), "trace_iou_weight"),
), "loss term", ConfigError, reserved=("total",))


class OccupancyFlowLoss(torch.nn.Module):
    """`loss(output [B, K, 4 C, H, W], targets of C classes) -> dict` of the weighted terms of `LOSS_TERMS`
    ("observed", "occluded", "flow", "trace", and those whose weight is not zero: "observed_iou",
    "trace_iou", one's own), each summed over the C classes, and their sum "total" (each a scalar tensor).
    Under DDP, training passes `over_ranks=True`, and every term's sums over cells are the global batch's
    (`ClassBatch.global_sum`), so that the ranks' mean gradient is that of one process holding the global
    batch (the means over cells need every rank to hold the same number of scenes, as the planned DDP epochs
    do)."""

    def __init__(self, config: LossConfig | None = None) -> None:
        super().__init__()
        self.config = config or LossConfig()

    def forward(self, output: torch.Tensor, targets: Targets, over_ranks: bool = False) -> dict[str, torch.Tensor]:
        """`over_ranks`: sum over the ranks of torch.distributed's group (a collective: every rank must call
        with it together)."""
        classes = targets.num_classes
        if output.shape[2] != classes * len(OUTPUT_CHANNELS):
            raise ConfigError(f"the model output has {output.shape[2]} channels a waypoint, {len(OUTPUT_CHANNELS)} "
                              f"for each class, but the targets hold {classes} class(es): build the targets for "
                              f"the model's output_classes (SampleBuilder(classes=model.output_classes))")
        weighted = [(term, self.config.weight(term)) for term in LOSS_TERMS]
        weighted = [(term, weight) for term, weight in weighted if term.always or weight]
        with torch.autocast(output.device.type, enabled=False):
            output = output.float()
            terms: dict[str, torch.Tensor] = {}
            for index in range(classes):
                batch = ClassBatch(class_output(output, index), targets.for_class(index), self.config, over_ranks)
                for term, weight in weighted:
                    value = weight * term.value(batch)
                    terms[term.key] = terms[term.key] + value if term.key in terms else value
        terms["total"] = sum(terms.values())
        return terms
