"""U-Net family (ULSTM, R2AttU, UNeXt) and the grid constant-velocity baseline `cv`."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from ofmpnet import models
from ofmpnet.models.unets import RecurrentConv, shift_groups

UNETS = ("ofmpnet_ulstm", "ofmpnet_ulstm_h", "ofmpnet_r2attu", "ofmpnet_unext_h")


@pytest.mark.parametrize("name", UNETS)
def test_small_model_trains(name, check_model):
    torch.manual_seed(0)
    model = models.create(name, preset="small")
    assert model.feature_config.task.grid_height_cells == model.feature_config.task.grid_width_cells == 128
    check_model(model)


@pytest.mark.parametrize("name", UNETS)
def test_paper_size_builds(name):
    model = models.create(name)
    task = model.feature_config.task
    assert (task.grid_height_cells, task.grid_width_cells, task.num_waypoints) == (256, 256, 8)
    assert 1e6 < sum(p.numel() for p in model.parameters()) < 1e8


@pytest.mark.parametrize("name", ("ofmpnet_ulstm", "ofmpnet_ulstm_h"))
def test_ulstm_state_depends_on_the_oldest_history_frame(name, history_frame_effect):
    """Frame 0 reaches the output only through the ConvLSTMs' recurrence (skips take the current frame)."""
    torch.manual_seed(0)
    assert history_frame_effect(models.create(name, preset="small"), step=0) > 1e-2


def test_r2attu_recurrence_steps_change_the_output():
    torch.manual_seed(0)
    twice = models.create("ofmpnet_r2attu", preset="small").eval()
    once = models.create("ofmpnet_r2attu", preset="small", steps=1).eval()
    once.load_state_dict(twice.state_dict())  # same weights, one recurrent step fewer
    inputs = twice.example_inputs(1, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert not torch.allclose(once(inputs), twice(inputs))
    layer = RecurrentConv(4, steps=1).eval()
    x = torch.randn(1, 4, 8, 8)
    with torch.no_grad():
        h1 = layer(x)
        layer.steps = 2
        assert torch.allclose(layer(x), layer.conv(x + h1))


def test_shift_groups_moves_each_group_with_zero_fill():
    x = torch.arange(5 * 6, dtype=torch.float32).view(1, 5, 1, 6).expand(1, 5, 3, 6)
    shifted = shift_groups(x, dim=3, shift_size=5)
    for group, offset in enumerate(range(-2, 3)):
        expected = torch.zeros(3, 6)
        for col in range(6):
            if 0 <= col - offset < 6:
                expected[:, col] = x[0, group, :, col - offset]
        assert torch.equal(shifted[0, group], expected)


def test_unext_learns_a_fixed_batch():
    """30 Adam steps on one batch, BCE on the occupancy and L1 on the flow: the loss clearly drops."""
    torch.manual_seed(0)
    model = models.create("ofmpnet_unext_h", preset="small")
    inputs = model.example_inputs(2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():  # targets: the constant-velocity future of these inputs
        target = models.create("cv", preset="small")(inputs)
    occupancy, flow = target[:, :, :2].sigmoid(), target[:, :, 2:]
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        out = model(inputs)
        loss = F.binary_cross_entropy_with_logits(out[:, :, :2], occupancy) + F.l1_loss(out[:, :, 2:], flow)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0], losses


def test_cv_moves_occupancy_along_the_history_flow():
    model = models.create("cv", preset="small")
    assert not list(model.parameters())
    inputs = model.example_inputs(2)
    inputs.history_occupancy.zero_()
    inputs.history_flow.zero_()
    # Input grid 256, output grid its centre 128: input cell (130, 120) is output cell (66, 56).
    inputs.history_occupancy[1, 0, -1, 130, 120] = 1
    inputs.history_flow[1, :, 130, 120] = torch.tensor([2.0, -1.0])  # backward: it came from 2 right, 1 up
    inputs.history_occupancy[1, 1, -1, 10, 10] = 1  # pedestrians are not vehicles: ignored
    out = model(inputs)
    assert out.shape == (2, 8, 4, 128, 128) and torch.isfinite(out).all()
    probability = out[:, :, :2].sigmoid()
    assert (probability[0] < 1e-3).all() and (probability[:, :, 1] < 1e-3).all()
    for k in range(8):
        row, col = 66 + (k + 1), 56 - 2 * (k + 1)
        occupied = (probability[1, k, 0] > 0.5).nonzero().tolist()
        assert occupied == [[row, col]]
        assert out[1, k, 2:, row, col].tolist() == [2.0, -1.0]
        assert out[1, k, 2:].abs().sum() == 3.0  # flow only where the vehicle is
