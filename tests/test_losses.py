"""The training loss: each term against a hand computation, the original's defects fixed (flow not
doubled, trace gradients into occupancy), the paper's recursive trace, finiteness on empty scenes, targets
from the grids, the paper's switches (plain BCE, the flow weighted by the true occupancy, the grid average, the
trace's soft IoU grounded as the trace), the paper-row configs' balance against a transcription of the
original formula, the as-written configs against a transcription of the paper's equations (ofmpnet.tex:253-288)
on Waymo's grids of the real sample and their flow weight against the code rows', and under DDP on two gloo
processes the gradient of one process holding the global batch, for both recipes' flow averages."""

from __future__ import annotations

import dataclasses
import math
import textwrap

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torchmetrics.functional.classification import binary_average_precision

from ofmpnet.configs import ROOT as BUILTIN_CONFIGS
from ofmpnet.data import read_scenes
from ofmpnet.errors import ConfigError
from ofmpnet.losses import (
    LossConfig,
    OccupancyFlowLoss,
    flow_grounded,
    flow_mask,
    focal_bce,
    masked_flow_l1,
    recursive_trace,
    soft_iou_loss,
    trace_bce,
    warp,
)
from ofmpnet.model_inputs import class_output, vehicle_output
from ofmpnet.run_config import load_run_config
from ofmpnet.samples import Targets, build_targets
from ofmpnet.task import TaskConfig

B, K, H, W = 2, 8, 16, 16


def _empty_targets() -> Targets:
    zeros = torch.zeros(B, K, H, W)
    return Targets(zeros, zeros.clone(), zeros.clone(), torch.zeros(B, K, 2, H, W))


def test_empty_scene_is_finite_with_finite_gradients():
    output = torch.randn(B, K, 4, H, W, requires_grad=True)
    terms = OccupancyFlowLoss()(output, _empty_targets())
    assert set(terms) == {"observed", "occluded", "flow", "trace", "total"}
    assert all(torch.isfinite(value) for value in terms.values())
    assert terms["flow"] == 0
    terms["total"].backward()
    assert torch.isfinite(output.grad).all()


def test_focal_bce_matches_the_formula():
    logits = torch.tensor([-2.0, 0.0, 3.0])
    target = torch.tensor([1.0, 0.0, 1.0])
    p = torch.sigmoid(logits)
    bce = -(target * torch.log(p) + (1 - target) * torch.log(1 - p))
    p_t = torch.where(target == 1, p, 1 - p)
    alpha_t = torch.where(target == 1, 0.25, 0.75)
    expected = alpha_t * (1 - p_t) ** 2 * bce + bce
    assert torch.allclose(focal_bce(logits, target, 0.25, 2.0), expected, atol=1e-6)


def test_flow_loss_is_the_mean_l1_over_cells_with_flow():
    """One cell of true flow (1, -2) at waypoint 0, predicted 0: L1 3, divided by K once (the original
    divided by half the cell count and so doubled it)."""
    true = torch.zeros(1, K, 2, H, W)
    true[0, 0, :, 3, 4] = torch.tensor([1.0, -2.0])
    pred = torch.zeros_like(true)
    assert masked_flow_l1(pred, true, torch.ones(K)).item() == pytest.approx(3.0 / K)
    pred[0, 0, :, 3, 4] = true[0, 0, :, 3, 4]
    pred[0, 3] = 5.0  # no true flow there: ignored
    assert masked_flow_l1(pred, true, torch.ones(K)).item() == 0.0


def test_time_weights():
    linear = LossConfig().time_weights(8)
    assert linear.mean().item() == pytest.approx(1.0)
    assert torch.allclose(linear, torch.arange(1, 9) / 4.5)
    assert torch.equal(LossConfig(time_weighting="none").time_weights(8), torch.ones(8))
    with pytest.raises(ConfigError):
        LossConfig(time_weighting="square")


def test_flow_term_weights_late_waypoints_more():
    true = torch.zeros(1, K, 2, H, W)
    true[0, :, 0, 5, 5] = 1.0
    early, late = true.clone(), true.clone()  # an error of 1 at the first / at the last waypoint only
    early[0, 0, 0, 5, 5] = 0.0
    late[0, -1, 0, 5, 5] = 0.0
    weights = LossConfig().time_weights(K)
    assert masked_flow_l1(late, true, weights) > masked_flow_l1(early, true, weights)


def test_warp_with_integer_flow_shifts_the_image():
    image = torch.arange(H * W, dtype=torch.float32).view(1, 1, H, W)
    flow = torch.zeros(1, 2, H, W)
    flow[:, 0] = 1.0  # dx: read one cell to the right
    flow[:, 1] = -2.0  # dy: read two cells up
    out = warp(image, flow)
    assert torch.allclose(out[0, 0, 2:, :-1], image[0, 0, :-2, 1:], atol=1e-3)
    assert out[0, 0, :2].abs().max() < 1e-3 and out[0, 0, :, -1].abs().max() < 1e-3  # zero outside


def test_trace_gradients_reach_occupancy_and_flow():
    targets = _empty_targets()
    targets.observed[:, :, 5:8, 5:8] = 1
    targets.flow_origin[:, :, 5:8, 6:9] = 1
    output = torch.zeros(B, K, 4, H, W, requires_grad=True)
    config = LossConfig(observed_weight=0, occluded_weight=0, flow_weight=0, trace_weight=1)
    with torch.no_grad():
        output[:, :, 2] = 0.3
    OccupancyFlowLoss(config)(output, targets)["total"].backward()
    for channel in range(4):
        assert output.grad[:, :, channel].abs().sum() > 0, channel


def test_trace_is_lowest_for_the_true_flow():
    targets = _empty_targets()
    targets.observed[:, :, 5:8, 5:8] = 1
    targets.flow_origin[:, :, 5:8, 7:10] = 1  # origin two cells right: true backward flow dx = +2
    config = LossConfig(observed_weight=0, occluded_weight=0, flow_weight=0, trace_weight=1)
    loss = OccupancyFlowLoss(config)

    def trace(dx: float) -> float:
        output = torch.full((B, K, 4, H, W), 8.0)  # confident occupancy everywhere
        output[:, :, 2], output[:, :, 3] = dx, 0.0
        return loss(output, targets)["trace"].item()

    assert trace(2.0) < trace(1.0) < trace(0.0)


@pytest.mark.parametrize("smoothing", [0.0, 0.01])
def test_trace_smoothing_keeps_the_true_flow_best_and_bounds_the_gradient_at_a_boxs_edge(smoothing):
    """A true vehicle cell that samples the origin a distance t inside a box's edge: without smoothing the
    trace's gradient in the flow grows as 1/t; with smoothing s it stays below 1/s."""
    targets = _empty_targets()
    targets.observed[:, :, 5:8, 5:8] = 1
    targets.flow_origin[:, :, 5:8, 7:10] = 1  # the true backward flow is dx = +2
    config = LossConfig(observed_weight=0, occluded_weight=0, flow_weight=0, trace_weight=1, trace_smoothing=smoothing)
    loss = OccupancyFlowLoss(config)

    def trace(dx: float) -> tuple[float, float]:
        output = torch.full((B, K, 4, H, W), 8.0)
        output[:, :, 2], output[:, :, 3] = dx, 0.0
        output.requires_grad_(True)
        value = loss(output, targets)["trace"]
        value.backward()
        return value.item(), output.grad[:, :, 2].abs().max().item() * B * K * H * W  # one cell's, unaveraged

    assert trace(2.0)[0] < trace(1.0)[0] < trace(0.0)[0]
    # dx = 1 + t: the cells at column 5 sample column 6 + t, t inside the origin's edge at column 7 - 1
    near, nearer = trace(1 + 1e-2)[1], trace(1 + 1e-4)[1]
    if smoothing:
        assert nearer < 1 / smoothing and nearer < 2 * near
    else:
        assert nearer > 50 * near > 50
    truth = torch.tensor([1.0, 0.0, 1.0])
    p = torch.tensor([0.3, 0.2, 0.0])
    expected = -(truth * torch.log(p + smoothing) + (1 - truth) * torch.log(1 - p + smoothing)) if smoothing else \
        -(truth * torch.log(p.clamp(1e-6)) + (1 - truth) * torch.log(1 - p))
    assert trace_bce(p, truth, smoothing).item() == pytest.approx(expected.mean().item(), rel=1e-6)


def test_weights_scale_terms():
    output = torch.randn(B, K, 4, H, W)
    targets = _empty_targets()
    targets.observed[:, :, 2, 2] = 1
    base = OccupancyFlowLoss(LossConfig(observed_weight=1.0))(output, targets)
    scaled = OccupancyFlowLoss(LossConfig(observed_weight=10.0))(output, targets)
    assert scaled["observed"].item() == pytest.approx(10 * base["observed"].item(), rel=1e-6)
    assert scaled["occluded"].item() == pytest.approx(base["occluded"].item())
    expected = F.binary_cross_entropy_with_logits(output[:, :, 0], targets.observed, reduction="none")
    assert base["observed"].item() >= expected.mean().item()


def test_soft_iou_loss_is_one_minus_the_soft_iou_over_the_batch_per_waypoint():
    truth = torch.zeros(B, K, H, W)
    truth[0, 0, 2:4, 2:4] = 1  # 4 true cells at waypoint 0, in scene 0
    truth[1, 1, 5, 5] = 1  # 1 true cell at waypoint 1, in scene 1
    p = torch.zeros_like(truth)
    p[0, 0, 2:4, 2:4] = 0.5  # waypoint 0: intersection 2, union 4 + 2 - 2 = 4 -> IoU 0.5
    p[1, 0, 9, 9] = 1.0  # ... plus a false positive in the other scene: union 5 -> IoU 0.4
    p[1, 1, 5, 5] = 1.0  # waypoint 1: exact -> IoU 1; waypoints 2-7: empty, not counted
    assert soft_iou_loss(p, truth).item() == pytest.approx(((1 - 0.4) + 0) / 2)
    assert soft_iou_loss(truth, truth).item() == 0
    assert soft_iou_loss(torch.zeros_like(truth), torch.zeros_like(truth)).item() == 0


def test_iou_terms_are_off_by_default_and_favour_the_committed_prediction():
    """A prediction hedged over the true cell and its neighbour (0.5 on each) costs IoU; committing to the
    true cell costs none. The flow grounding (zero flow, origin at the true cell) masks the neighbour."""
    targets = _empty_targets()
    targets.observed[:, :, 5, 5] = 1
    targets.flow_origin[:, :, 5, 5] = 1
    config = LossConfig(observed_weight=0, occluded_weight=0, flow_weight=0, trace_weight=0,
                        observed_iou_weight=1, trace_iou_weight=1)
    sharp = torch.full((B, K, 4, H, W), -20.0)
    sharp[:, :, 2:] = 0
    sharp[:, :, 0, 5, 5] = 20
    blurred = sharp.clone()
    blurred[:, :, 0, 5, 4:6] = 0  # p = 0.5 on the true cell and its neighbour
    sharp_terms, blurred_terms = OccupancyFlowLoss(config)(sharp, targets), OccupancyFlowLoss(config)(blurred, targets)
    assert sharp_terms["observed_iou"].item() == pytest.approx(0, abs=1e-6)
    assert sharp_terms["trace_iou"].item() == pytest.approx(0, abs=1e-6)
    assert blurred_terms["observed_iou"].item() == pytest.approx(1 - 0.5 / 1.5, rel=1e-5)
    assert blurred_terms["trace_iou"].item() == pytest.approx(1 - 0.5 / 1.0, rel=1e-5)
    assert "observed_iou" not in OccupancyFlowLoss()(sharp, targets)
    terms = OccupancyFlowLoss(LossConfig(observed_iou_weight=1, trace_iou_weight=1))(
        torch.randn(B, K, 4, H, W, requires_grad=True), _empty_targets())
    assert all(torch.isfinite(value) for value in terms.values())


def test_loss_under_bf16_autocast_is_float32():
    output = torch.randn(B, K, 4, H, W).bfloat16()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        terms = OccupancyFlowLoss()(output, _empty_targets())
    assert terms["total"].dtype == torch.float32 and math.isfinite(terms["total"].item())


def test_recursive_trace_equals_the_hand_unrolled_recursion():
    """W_1 = F_1 o O_0, W_2 = F_2 o W_1, ... with the per-waypoint flows; integer flows move whole cells."""
    start = torch.zeros(1, H, W)
    start[0, 4:6, 4:6] = 1
    flow = torch.zeros(1, 3, 2, H, W)
    flow[0, 0, 0] = -1.0  # waypoint 1: read one cell to the left, so the box moves right by one
    flow[0, 1, 1] = -2.0  # waypoint 2: the box moves down by two
    flow[0, 2, 0, :, :8] = 0.5  # waypoint 3: half a cell, in the left half only (bilinear)
    expected = []
    trace = start[:, None]
    for k in range(3):
        trace = warp(trace, flow[:, k])
        expected.append(trace[:, 0])
    traces = recursive_trace(start, flow)
    assert torch.allclose(traces, torch.stack(expected, dim=1))
    assert torch.allclose(traces[0, 1, 6:8, 5:7], torch.ones(2, 2), atol=1e-5)  # moved right 1, down 2
    assert traces[0, 1].sum().item() == pytest.approx(4, abs=1e-4)
    assert traces[0, 2, 6:8, 4].tolist() == pytest.approx([0.5, 0.5], abs=1e-5)


def test_recursive_trace_term_carries_earlier_flow_errors():
    """A wrong flow at waypoint 1 only: the per-waypoint trace blames waypoint 1 alone, the recursive one
    every later waypoint too, so its loss is higher; with the true flows both are at their floor."""
    targets = _empty_targets()
    targets.flow_origin[:, 0, 5:8, 5:8] = 1  # the current occupancy
    for k in range(K):  # a box moving right one cell per waypoint
        targets.observed[:, k, 5:8, 6 + k: 9 + k] = 1
        if k:
            targets.flow_origin[:, k] = targets.observed[:, k - 1]
    output = torch.full((B, K, 4, H, W), 8.0)
    output[:, :, 2], output[:, :, 3] = -1.0, 0.0
    config = {"observed_weight": 0, "occluded_weight": 0, "flow_weight": 0, "trace_weight": 1}
    per_waypoint = OccupancyFlowLoss(LossConfig(**config))
    recursive = OccupancyFlowLoss(LossConfig(**config, trace="recursive"))
    assert max(recursive(output, targets)["trace"].item(), per_waypoint(output, targets)["trace"].item()) < 1e-5
    output[:, 0, 2] = 0.0
    assert recursive(output, targets)["trace"] > 2 * per_waypoint(output, targets)["trace"]
    with pytest.raises(ConfigError, match="trace"):
        LossConfig(trace="cumulative")


def test_occupancy_loss_bce_is_the_plain_cross_entropy():
    """`occupancy_loss: bce` is the mean binary cross-entropy, the paper's; the default adds the focal loss."""
    output = torch.randn(B, K, 4, H, W, generator=torch.Generator().manual_seed(1)) * 3
    targets = _empty_targets()
    targets.observed[:, :, 2:5, 2:5] = 1
    targets.occluded[:, 3:, 8, 8] = 1
    ones = {"observed_weight": 1, "occluded_weight": 1}
    bce = OccupancyFlowLoss(LossConfig(**ones, occupancy_loss="bce"))(output, targets)
    focal = OccupancyFlowLoss(LossConfig(**ones))(output, targets)
    for channel, term in enumerate(("observed", "occluded")):
        truth = getattr(targets, term)
        expected = F.binary_cross_entropy_with_logits(output[:, :, channel], truth)
        assert bce[term].item() == pytest.approx(expected.item(), rel=1e-6)
        assert focal[term].item() > 1.01 * bce[term].item()
    with pytest.raises(ConfigError, match="occupancy_loss"):
        LossConfig(occupancy_loss="focal")


def _standing_vehicle() -> Targets:
    """A vehicle standing at (5, 5) at every waypoint: occupied, true flow 0."""
    targets = _empty_targets()
    targets.observed[:, :, 5, 5] = 1
    return targets


def test_flow_mask_true_occupancy_penalises_flow_on_a_standing_vehicle():
    """A flow of (1, -2) predicted on a standing vehicle: the code's mask (non-zero true flow) does not see
    it, the paper's O_t does: L1 3 at each of the B x K occupied cells, a mean of 3 over them."""
    targets = _standing_vehicle()
    output = torch.zeros(B, K, 4, H, W)
    output[:, :, 2, 5, 5], output[:, :, 3, 5, 5] = 1.0, -2.0
    flow_only = {"observed_weight": 0, "occluded_weight": 0, "trace_weight": 0, "time_weighting": "none"}
    assert OccupancyFlowLoss(LossConfig(**flow_only))(output, targets)["flow"].item() == 0
    occupied = OccupancyFlowLoss(LossConfig(**flow_only, flow_mask="true_occupancy"))
    assert occupied(output, targets)["flow"].item() == pytest.approx(3.0)
    # one occupied cell a scene and waypoint
    assert flow_mask(targets, "true_occupancy").sum(dim=(0, 2, 3)).tolist() == [float(B)] * K
    targets.occluded[:, :, 5, 5] = 1  # observed and occluded at once: clipped to 1
    assert occupied(output, targets)["flow"].item() == pytest.approx(3.0)
    with pytest.raises(ConfigError, match="flow_mask"):
        LossConfig(flow_mask="occupancy")


def test_flow_average_grid_divides_by_the_cells_of_the_grid():
    """One cell with L1 3 at waypoint 0: the mean over masked cells is 3 / K, the grid's 3 / (B K H W)."""
    targets = _empty_targets()
    targets.flow[0, 0, :, 3, 4] = torch.tensor([1.0, -2.0])
    targets.observed[0, 0, 3, 4] = 1
    output = torch.zeros(B, K, 4, H, W)
    flow_only = {"observed_weight": 0, "occluded_weight": 0, "trace_weight": 0, "time_weighting": "none"}
    for mask in ("true_flow", "true_occupancy"):
        masked = OccupancyFlowLoss(LossConfig(**flow_only, flow_mask=mask))
        grid = OccupancyFlowLoss(LossConfig(**flow_only, flow_mask=mask, flow_average="grid"))
        assert masked(output, targets)["flow"].item() == pytest.approx(3.0 / K)
        assert grid(output, targets)["flow"].item() == pytest.approx(3.0 / (B * K * H * W))
        # the time weights apply per waypoint, as in the masked mean: w_1 = 1 / 4.5 of linear
        linear = OccupancyFlowLoss(LossConfig(**{**flow_only, "time_weighting": "linear"}, flow_mask=mask,
                                              flow_average="grid"))
        assert linear(output, targets)["flow"].item() == pytest.approx(3.0 / 4.5 / (B * K * H * W))
    with pytest.raises(ConfigError, match="flow_average"):
        LossConfig(flow_average="mean")


def test_trace_iou_grounds_as_the_trace_does():
    """The soft-IoU of the trace (`trace_iou`) uses the trace's own grounding: with `trace: recursive` it is
    the IoU of the recursive warp, not of the per-waypoint one (it was the per-waypoint one whatever `trace`
    said). A wrong flow at waypoint 1 of a moving box: the recursive IoU term carries it to every later
    waypoint, the per-waypoint one to waypoint 1 alone."""
    targets = _empty_targets()
    targets.flow_origin[:, 0, 5:8, 5:8] = 1
    for k in range(K):
        targets.observed[:, k, 5:8, 6 + k: 9 + k] = 1
        if k:
            targets.flow_origin[:, k] = targets.observed[:, k - 1]
    output = torch.full((B, K, 4, H, W), 8.0)
    output[:, :, 2], output[:, :, 3] = -1.0, 0.0
    output[:, 0, 2] = 0.0  # waypoint 1's flow wrong
    config = {"observed_weight": 0, "occluded_weight": 0, "flow_weight": 0, "trace_weight": 0, "trace_iou_weight": 1}
    terms = {mode: OccupancyFlowLoss(LossConfig(**config, trace=mode))(output, targets)["trace_iou"].item()
             for mode in ("per_waypoint", "recursive")}
    for mode, value in terms.items():
        assert value == pytest.approx(soft_iou_loss(*flow_grounded(output, targets, mode)).item(), rel=1e-6), mode
    assert terms["recursive"] > 2 * terms["per_waypoint"] > 0


# The paper-row configs and the original formula they must balance like.
PAPER_ROWS = sorted((BUILTIN_CONFIGS / "womd").glob("*.yaml"))


def _original_terms(output: torch.Tensor, targets: Targets, time_weighted: bool) -> dict[str, float]:
    """A transcription of the original's loss, OFMPNet core/losses/loss.py `OGMFlow_loss` as tools/train.py:31-34
    and 136-137 build it (use_focal_loss, use_gt, weights 1000 / 1000 / 1): the observed, occluded and flow
    terms. Per waypoint k: focal + BCE summed over cells, x1000 / cells (loss.py:204-223); the flow's L1
    summed over cells with true flow, over half their count (loss.py:306-325), times (k + 1) (loss.py:162) or
    1 (the rows without WL) and the gate res_k: 1 where the average precision of the true flow's warp of the
    origin, masked by the true occupancy, is positive (loss.py:150-158); means over waypoints, the flow's over
    the sum of the gates (loss.py:183-185)."""
    def occupancy_xe(logits: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
        logits, true = logits.flatten(1), true.flatten(1)
        p = torch.sigmoid(logits)
        ce = F.binary_cross_entropy_with_logits(logits, true, reduction="none")
        p_t = p * true + (1 - p) * (1 - true)
        alpha_t = 0.25 * true + 0.75 * (1 - true)
        focal = (alpha_t * ce * (1 - p_t) ** 2).sum(dim=-1)
        return 1000.0 * (focal.sum() + ce.sum()) / logits.numel()

    num_waypoints = output.shape[1]
    observed, occluded, flows, gates = [], [], [], []
    for k in range(num_waypoints):
        observed.append(occupancy_xe(output[:, k, 0], targets.observed[:, k]))
        occluded.append(occupancy_xe(output[:, k, 1], targets.occluded[:, k]))
        true_flow, pred_flow = targets.flow[:, k].movedim(1, -1), output[:, k, 2:].movedim(1, -1)  # [B, H, W, 2]
        exists = ((true_flow[..., :1] != 0) | (true_flow[..., 1:] != 0)).float()
        diff_sum = torch.linalg.norm((true_flow - pred_flow) * exists, ord=1, dim=-1).sum()
        half_count = exists.sum() / 2
        mean_diff = diff_sum / half_count if half_count > 0 else torch.tensor(0.0)
        true_all = torch.clamp(targets.observed[:, k] + targets.occluded[:, k], 0, 1)
        warped = warp(targets.flow_origin[:, k, None], targets.flow[:, k])[:, 0]
        precision = binary_average_precision(warped * true_all, true_all.to(torch.int8), thresholds=100)
        gate = float((1 - precision) < 1.0)
        flows.append(((k + 1) if time_weighted else 1) * gate * mean_diff)
        gates.append(gate)
    return {"observed": float(sum(observed) / num_waypoints), "occluded": float(sum(occluded) / num_waypoints),
            "flow": float(sum(flows) / sum(gates))}


def _moving_boxes(seed: int, height: int = 32, width: int = 32) -> tuple[torch.Tensor, Targets]:
    """Fixed tensors: a random prediction, and per scene three boxes moving at their own velocities (so every
    waypoint holds vehicles with non-zero flow), one of them occluded at the later waypoints."""
    generator = torch.Generator().manual_seed(seed)
    batch = 2
    observed = torch.zeros(batch, K, height, width)
    occluded, origin = torch.zeros_like(observed), torch.zeros_like(observed)
    flow = torch.zeros(batch, K, 2, height, width)
    for b in range(batch):
        for box in range(3):
            row, col = (int(v) for v in torch.randint(4, 12, (2,), generator=generator))
            drow, dcol = (int(v) for v in torch.randint(1, 3, (2,), generator=generator))
            for k in range(-1, K):
                top, left = row + drow * (k + 1), col + dcol * (k + 1)
                if k >= 0:
                    grid = occluded if box == 2 and k >= 4 else observed
                    grid[b, k, top: top + 3, left: left + 3] = 1
                    flow[b, k, 0, top: top + 3, left: left + 3] = -dcol
                    flow[b, k, 1, top: top + 3, left: left + 3] = -drow
                if k + 1 < K:
                    origin[b, k + 1, top: top + 3, left: left + 3] = 1
    output = torch.randn(batch, K, 4, height, width, generator=generator) * 2
    output[:, :, 2:] *= 3
    return output, Targets(observed, occluded, origin, flow)


@pytest.fixture(scope="module")
def balance_batches(womd_dir) -> dict[str, tuple[torch.Tensor, Targets, dict[bool, dict[str, float]]]]:
    """Fixed tensors and a batch of the real WOMD sample (a random prediction), each with the original
    formula's terms with and without time weights."""
    scenes = list(read_scenes(str(womd_dir / "motion_data_one_example.tfrecord")))
    real_targets = build_targets(scenes, TaskConfig())
    real_output = torch.randn((1, K, 4, 256, 256), generator=torch.Generator().manual_seed(0)) * 4
    batches = {"fixed": _moving_boxes(0), "real": (real_output, real_targets)}
    return {
        where: (output, targets, {weighted: _original_terms(output, targets, weighted) for weighted in (False, True)})
        for where, (output, targets) in batches.items()
    }


@pytest.mark.parametrize("config_path", PAPER_ROWS, ids=lambda path: path.stem)
def test_paper_row_loss_balance_is_the_originals(config_path, balance_batches):
    """Every paper-row config weighs the observed, occluded and flow terms within 2% of the original formula,
    on fixed tensors and on a batch of the real WOMD sample; the ratios are printed."""
    loss = OccupancyFlowLoss(load_run_config(config_path).loss)
    time_weighted = loss.config.time_weighting == "linear"
    for where, (output, targets, originals) in balance_batches.items():
        ours = loss(output, targets)
        original = originals[time_weighted]
        ratios = {term: ours[term].item() / original[term] for term in original}
        print(f"{config_path.stem} {where}: ours/original " + ", ".join(f"{t} {r:.4f}" for t, r in ratios.items()))
        assert all(abs(ratio - 1) <= 0.02 for ratio in ratios.values()), (config_path.stem, where, ratios)


# The as-written configs and the paper's equations (ofmpnet.tex:253-288) they must compute.
AS_WRITTEN_ROWS = sorted((BUILTIN_CONFIGS / "womd" / "as_written").glob("*.yaml"))


def _bilinear_backward_warp(image: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """out(x, y) = image at (x + dx(x, y), y + dy(x, y)), bilinear between the four cells around that
    point, 0 outside the grid: F o image for a backward flow (ofmpnet.tex:176, 273-276). image [B, H, W],
    flow [B, 2, H, W] (dx along the width x, dy along the height y), by the corners' weights, not by
    grid_sample."""
    batch, height, width = image.shape
    ys, xs = torch.meshgrid(torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64),
                            indexing="ij")
    sx, sy = xs + flow[:, 0].double(), ys + flow[:, 1].double()
    x0, y0 = torch.floor(sx), torch.floor(sy)
    out = torch.zeros(batch, height, width, dtype=torch.float64)
    scenes = torch.arange(batch)[:, None, None].expand(batch, height, width)
    for cx, cy in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
        weight = (1 - (sx - cx).abs()) * (1 - (sy - cy).abs())
        inside = (cx >= 0) & (cx <= width - 1) & (cy >= 0) & (cy <= height - 1)
        values = image.double()[scenes, cy.clamp(0, height - 1).long(), cx.clamp(0, width - 1).long()]
        out += torch.where(inside, weight * values, torch.zeros(()))
    return out


def _paper_loss(output: torch.Tensor, classes: list[tuple[torch.Tensor, ...]], lambdas: tuple[float, float, float],
                w: torch.Tensor) -> dict[str, float]:
    """ofmpnet.tex:253-288, term by term, in float64, with explicit sums over the classes K, t, x and y:

        L_O = sum_t,x,y CE(Ohat_t, O_t), for the observed and for the occluded grid (ofmpnet.tex:255)
        L_F = sum_t,x,y w_t |Fhat_t - F_t|_1 O_t, O_t the true occupancy of all agents of the class (ofmpnet.tex:269)
        W_t = Fhat_t o W_{t-1}, W_0 = O_0 (ofmpnet.tex:275-277)
        L_W = sum_t,x,y H(W_t Ohat_t, O_t), Ohat_t = clip(Ohat_b + Ohat_c, 0, 1) (ofmpnet.tex:281)
        L = sum_K 1 / (H W T_f) (lambda_O L_O + lambda_F L_F + lambda_W L_W), "K: all classes" (ofmpnet.tex:286-288),
            averaged over scenes.

    `output` [B, T_f, 4 C, H, W]: class c's logits and flow at channels 4c..4c+3; `classes`: per class its truth
    (observed, occluded [B, T_f, H, W], flow [B, T_f, 2, H, W], current O_0 [B, H, W]); `w` [T_f]. H of a
    probability of 0 where O_t = 1 is infinite, so W_t Ohat_t is clamped to [1e-6, 1 - 1e-6]."""
    output = output.double()
    batch, steps, _, height, width = output.shape
    lambda_o, lambda_f, lambda_w = lambdas
    terms = {"observed": 0.0, "occluded": 0.0, "flow": 0.0, "trace": 0.0}
    for c, (observed, occluded, flow, current) in enumerate(classes):  # sum_K
        mine = output[:, :, 4 * c: 4 * c + 4]
        for b in range(batch):
            warped = current[b : b + 1].double()  # W_0 = O_0
            sums = dict.fromkeys(terms, 0.0)
            for t in range(steps):
                p_b, p_c = torch.sigmoid(mine[b, t, 0]), torch.sigmoid(mine[b, t, 1])
                o_b, o_c = observed[b, t].double(), occluded[b, t].double()
                o_all = torch.clamp(o_b + o_c, 0, 1)
                sums["observed"] += float(-(o_b * torch.log(p_b) + (1 - o_b) * torch.log(1 - p_b)).sum())
                sums["occluded"] += float(-(o_c * torch.log(p_c) + (1 - o_c) * torch.log(1 - p_c)).sum())
                l1 = (mine[b, t, 2] - flow[b, t, 0].double()).abs() + (mine[b, t, 3] - flow[b, t, 1].double()).abs()
                sums["flow"] += float(w[t]) * float((l1 * o_all).sum())
                warped = _bilinear_backward_warp(warped, mine[b : b + 1, t, 2:])  # W_t = Fhat_t o W_{t-1}
                q = (warped[0] * torch.clamp(p_b + p_c, 0, 1)).clamp(1e-6, 1 - 1e-6)
                sums["trace"] += float(-(o_all * torch.log(q) + (1 - o_all) * torch.log(1 - q)).sum())
            cells = height * width * steps
            for term, weight in (("observed", lambda_o), ("occluded", lambda_o), ("flow", lambda_f),
                                 ("trace", lambda_w)):
                terms[term] += weight * sums[term] / cells / batch
    terms["total"] = sum(terms.values())
    return terms


ALL_CLASSES = ("vehicles", "pedestrians", "cyclists")


@pytest.fixture(scope="module")
def golden_batch(womd_dir) -> tuple[torch.Tensor, Targets, list[torch.Tensor]]:
    """Waymo's reference grids of the real WOMD sample (not the project's rendering) twice, as a batch of 2, for
    the three classes (ALL_CLASSES), with two predictions [2, K, 12, 256, 256]: random logits and flows, and a
    noisy copy of the truth (flows near the true ones, so that the recursive warp carries occupancy); and each
    class's current occupancy O_0."""
    grids = np.load(womd_dir / "golden" / "one_example_challenge_grids.npz")

    def class_targets(agents: str) -> Targets:
        grid = lambda key: torch.from_numpy(grids[f"waypoint/{agents}/{key}"])[None].repeat(2, 1, 1, 1, 1)  # noqa: E731
        return Targets(grid("observed_occupancy")[..., 0], grid("occluded_occupancy")[..., 0],
                       grid("flow_origin_occupancy")[..., 0], grid("flow").movedim(-1, 2).contiguous())

    vehicles, *others = (class_targets(agents) for agents in ALL_CLASSES)
    stacked = (torch.stack([getattr(other, name) for other in others], dim=1)
               for name in ("observed", "occluded", "flow_origin", "flow"))
    targets = Targets(vehicles.observed, vehicles.occluded, vehicles.flow_origin, vehicles.flow, *stacked)
    currents = [torch.from_numpy(grids[f"timestep/{agents}/current_occupancy"][..., 0])[None].repeat(2, 1, 1)
                for agents in ALL_CLASSES]
    generator = torch.Generator().manual_seed(0)
    noise = torch.randn(2, K, 4 * len(ALL_CLASSES), 256, 256, generator=generator)
    output = noise * 4
    for c in range(len(ALL_CLASSES)):
        truth, mine, jitter = targets.for_class(c), output[1, :, 4 * c: 4 * c + 4], noise[1, :, 4 * c: 4 * c + 4]
        mine[:, 0] = 8 * truth.observed[1] - 4 + 2 * jitter[:, 0]
        mine[:, 1] = 8 * truth.occluded[1] - 4 + 2 * jitter[:, 1]
        mine[:, 2:] = truth.flow[1] + 0.5 * jitter[:, 2:]
    return output, targets, currents


_PAPER_TERMS: dict[tuple, dict[str, float]] = {}


@pytest.mark.parametrize("config_path", AS_WRITTEN_ROWS, ids=lambda path: path.stem)
def test_as_written_loss_is_the_papers_equations_on_the_real_womd_sample(config_path, golden_batch):
    """Every as-written config's loss, on Waymo's grids of the real sample, equals a direct transcription of
    ofmpnet.tex:253-288 (`_paper_loss`), summed over the classes (the config's model predicts all three), term
    by term, to float32 rounding; the largest relative difference is printed. W_0 = O_0 is the flow origin of
    waypoint 1 (checked, each class), the lambdas and w_t the config's."""
    output, targets, currents = golden_batch
    run = load_run_config(config_path)
    assert tuple(run.model.overrides["output_classes"]) == ALL_CLASSES  # the sum over "K: all classes"
    classes = [targets.for_class(c) for c in range(len(ALL_CLASSES))]
    for truth, current in zip(classes, currents):
        assert torch.equal(truth.flow_origin[:, 0], current)  # what losses.py starts the recursion from
    config = run.loss
    assert config.observed_weight == config.occluded_weight  # the paper's one lambda_O
    ours = OccupancyFlowLoss(config)(output, targets)
    lambdas, weights = (config.observed_weight, config.flow_weight, config.trace_weight), config.time_weights(K)
    key = (lambdas, tuple(weights.tolist()))  # the rows share two losses: each transcribed once (~5 s)
    if key not in _PAPER_TERMS:
        truths = [(truth.observed, truth.occluded, truth.flow, current) for truth, current in zip(classes, currents)]
        _PAPER_TERMS[key] = _paper_loss(output, truths, lambdas, weights)
    paper = _PAPER_TERMS[key]
    differences = {term: abs(ours[term].item() - paper[term]) / abs(paper[term]) for term in paper}
    print(f"{config_path.stem}: largest relative difference to the paper's equations "
          f"{max(differences.values()):.2e} ({max(differences, key=differences.get)}); " +
          ", ".join(f"{term} {paper[term]:.4g}" for term in paper))
    assert all(value > 0 for value in paper.values())
    # float32 rounding: 1e-6 of the sums over 2 x 8 x 256 x 256 cells, but the trace's warp is grid_sample's,
    # whose float32 normalisation of the sample point (x 2 / (W - 1) - 1, and back) rounds it by up to ~4e-5
    # of a cell at W = 256; the cross-entropy's log, steep near the 1e-6 clamp, magnifies that to ~1e-4. In
    # float64 the two warps agree to 1e-12 (the next test): the same recursion.
    tolerance = {"observed": 1e-6, "occluded": 1e-6, "flow": 1e-6, "trace": 2e-4, "total": 3e-5}
    assert all(differences[term] < tolerance[term] for term in paper), differences


def test_the_recursive_trace_is_the_transcriptions_warp_in_float64(golden_batch):
    """losses.recursive_trace (grid_sample) and the transcription's own bilinear warp give the same W_t to
    1e-12 in float64 on the real sample's O_0 and the batch's flows."""
    output, _, currents = golden_batch
    flow = vehicle_output(output)[:, :, 2:]
    exact = recursive_trace(currents[0].double(), flow.double())
    mine = currents[0].double()
    for t in range(K):
        mine = _bilinear_backward_warp(mine, flow[:, t])
        assert (exact[:, t] - mine).abs().max() < 1e-12, t


def test_as_written_flow_weight_keeps_the_codes_balance_on_the_real_womd_sample(golden_batch):
    """The as-written lambda_F (src/ofmpnet/configs/womd_as_written.yaml: 52, the WL row 250) is the code recipe's flow
    weight re-measured for the grid average: at a zero flow prediction on the real sample, each as-written
    row's flow term is within 2% of its code row's (src/ofmpnet/configs/womd/<row>.yaml)."""
    targets = golden_batch[1].for_class(0)  # the vehicles: the code recipe's class
    output = torch.zeros(2, K, 4, 256, 256)
    for path in AS_WRITTEN_ROWS:
        written = OccupancyFlowLoss(load_run_config(path).loss)(output, targets)["flow"].item()
        code = OccupancyFlowLoss(load_run_config(path.parents[1] / path.name).loss)(output, targets)["flow"].item()
        print(f"{path.stem}: as-written / code flow term {written / code:.4f}")
        assert written == pytest.approx(code, rel=0.02), path.stem


# Under DDP: 2 gloo processes, each with half of a global batch, against one process with all of it. ALL_TERMS
# is the code recipe's flow (mean over the cells with true flow, so the global cell counts); the two others
# weigh the flow by the true occupancy, one averaged over those cells (global counts of occupied cells), one
# over the grid as the paper (no counts), with the paper's other switches.
ALL_TERMS = LossConfig(observed_iou_weight=400, trace_iou_weight=100, flow_weight=2)
DDP_CONFIGS = {
    "code": ALL_TERMS,
    "occupied_cells": dataclasses.replace(ALL_TERMS, flow_mask="true_occupancy"),
    "as_written": dataclasses.replace(ALL_TERMS, occupancy_loss="bce", flow_mask="true_occupancy",
                                      flow_average="grid", trace="recursive", flow_weight=200),
}


def _global_batch(scenes: int = 4) -> tuple[torch.nn.Module, torch.Tensor, Targets]:
    """A tiny model (a convolution to [N, K, 4, H, W]), its inputs and sparse targets with flow, seeded; the
    even scenes (rank 0's) are busier than the odd ones, so that the ranks' own soft IoUs and cell counts
    differ; about a third of the occupied cells stand (no true flow)."""
    generator = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    model = torch.nn.Conv2d(3, K * 4, 3, padding=1)
    inputs = torch.randn(scenes, 3, H, W, generator=generator)
    density = torch.tensor([0.2, 0.02] * (scenes // 2))[:, None, None, None]
    observed = (torch.rand(scenes, K, H, W, generator=generator) < density).float()
    occluded = (torch.rand(scenes, K, H, W, generator=generator) < density / 2).float()
    origin = (torch.rand(scenes, K, H, W, generator=generator) < density).float()
    moving = (observed + occluded).clamp(max=1) * (torch.rand(scenes, K, H, W, generator=generator) < 0.7)
    flow = torch.randn(scenes, K, 2, H, W, generator=generator) * moving[:, :, None]  # a third standing
    return model, inputs, Targets(observed, occluded, origin, flow)


def _forward(model: torch.nn.Module, inputs: torch.Tensor) -> torch.Tensor:
    return model(inputs).unflatten(1, (K, 4))


def _one_thread_loss(config: LossConfig, model: torch.nn.Module, inputs: torch.Tensor,
                     targets: Targets) -> dict[str, torch.Tensor]:
    """The loss terms of one process on one intra-op thread, with the gradient in `model`: whatever threads
    the test process has (2 without xdist), the float sums then run in the order of the one-thread workers."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        terms = OccupancyFlowLoss(config)(_forward(model, inputs), targets)
        terms["total"].backward()
    finally:
        torch.set_num_threads(threads)
    return terms


_DDP_LOSS_WORKER = textwrap.dedent("""
    import json, sys
    import torch, torch.distributed as dist
    sys.path.insert(0, {tests!r})
    from test_losses import DDP_CONFIGS, _forward, _global_batch
    from ofmpnet.losses import OccupancyFlowLoss
    rank = int(sys.argv[1])
    dist.init_process_group("gloo", init_method={store!r}, rank=rank, world_size=2)
    results = {{}}
    for name, config in DDP_CONFIGS.items():
        for over_ranks in (True, False) if name == "code" else (True,):
            model, inputs, targets = _global_batch()
            ddp = torch.nn.parallel.DistributedDataParallel(model)
            mine = targets.map(lambda tensor: tensor[rank::2])
            loss = OccupancyFlowLoss(config)
            terms = loss(_forward(ddp, inputs[rank::2]), mine, over_ranks=over_ranks)  # as training passes it
            terms["total"].backward()  # DDP averages the gradients over the ranks
            results[f"{{name}} {{over_ranks}}"] = {{
                "terms": {{term: value.item() for term, value in terms.items()}},
                "grad": torch.cat([p.grad.flatten() for p in model.parameters()]).tolist()}}
    dist.barrier()  # both ranks done before either tears gloo down (a peer gone mid-teardown aborts the other)
    dist.destroy_process_group()
    print(json.dumps(results))
""")


def test_ddp_over_two_gloo_processes_has_the_gradient_of_one_process_with_the_global_batch(two_gloo_workers):
    """With `over_ranks` each rank's soft-IoU terms are the global batch's, and the gradient that DDP averages
    over the ranks is one process's on the whole batch, with no further scaling: the all-reduce's backward
    sums the ranks' gradients, DDP's average divides the sum back. The flow term's mean over masked cells
    gets the global counts (of cells with true flow, or of occupied cells); the grid average needs none; the
    other means over cells are the global means for equal halves. Without `over_ranks` the IoU terms and the
    flow's counts are the ranks' own and the gradient is not the global batch's."""
    outputs = two_gloo_workers(_DDP_LOSS_WORKER)
    for name, config in DDP_CONFIGS.items():
        model, inputs, targets = _global_batch()
        single = _one_thread_loss(config, model, inputs, targets)  # the workers' one thread: the same rounding
        expected = torch.cat([p.grad.flatten() for p in model.parameters()])
        assert single["observed_iou"] > 0 and single["trace_iou"] > 0 and single["flow"] > 0
        for over_ranks in (True, False) if name == "code" else (True,):
            ranks = [output[f"{name} {over_ranks}"] for output in outputs]
            grads = [torch.tensor(rank["grad"]) for rank in ranks]
            assert torch.equal(grads[0], grads[1])  # DDP's all-reduce
            apart = float((grads[0] - expected).norm() / expected.norm())
            print(f"{name}, over_ranks={over_ranks}: the DDP gradient is apart from one process's by {apart:.3g} "
                  "of its norm")
            if over_ranks:
                assert apart < 1e-6, (name, apart)
                for rank in ranks:
                    for term in ("observed_iou", "trace_iou"):
                        assert rank["terms"][term] == pytest.approx(single[term].item(), rel=1e-6), (name, term)
                # Averaged over the ranks, as Lightning logs it, the total is the global batch's.
                mean_total = sum(rank["terms"]["total"] for rank in ranks) / 2
                assert mean_total == pytest.approx(single["total"].item(), rel=1e-6), name
            else:
                assert apart > 1e-3, apart
                assert ranks[0]["terms"]["observed_iou"] != pytest.approx(ranks[1]["terms"]["observed_iou"],
                                                                          rel=1e-2)


def _three_classes(seed: int) -> tuple[torch.Tensor, Targets]:
    """`_moving_boxes` of three seeds as the output [2, K, 12, H, W] and Targets of three classes."""
    (output, vehicles), *others = (_moving_boxes(seed + c) for c in range(3))
    stacked = (torch.stack([getattr(targets, name) for _, targets in others], dim=1)
               for name in ("observed", "occluded", "flow_origin", "flow"))
    targets = Targets(vehicles.observed, vehicles.occluded, vehicles.flow_origin, vehicles.flow, *stacked)
    return torch.cat([output, *(part for part, _ in others)], dim=2), targets


@pytest.mark.parametrize("name", DDP_CONFIGS)
def test_the_loss_of_three_classes_is_the_sum_of_each_classs_loss(name):
    """Each term over three classes is the sum of three single-class losses (each class's output channels
    against its targets alone), for the code recipe's terms, the masked flow over occupied cells and the
    paper's switches."""
    loss = OccupancyFlowLoss(DDP_CONFIGS[name])
    output, targets = _three_classes(3)
    together = loss(output, targets)
    alone = [loss(class_output(output, c), targets.for_class(c)) for c in range(3)]
    assert together.keys() == alone[0].keys()
    for term in together:
        expected = alone[0][term] + alone[1][term] + alone[2][term]
        torch.testing.assert_close(together[term], expected, rtol=1e-6, atol=0, msg=term)
    assert all(single["flow"] > 0 and single["trace"] > 0 for single in alone)


def test_output_and_targets_of_other_numbers_of_classes_are_refused():
    output, targets = _three_classes(3)
    loss = OccupancyFlowLoss()
    with pytest.raises(ConfigError, match="output_classes"):
        loss(vehicle_output(output), targets)
    with pytest.raises(ConfigError, match="output_classes"):
        loss(output, targets.for_class(0))
