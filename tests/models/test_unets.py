"""U-Net family (ULSTM, R2AttU, UNeXt), beyond the one model check of
`test_all_models.py` (which runs at the small preset's 128x128 grid); their blocks are tested in `test_layers.py`."""

from __future__ import annotations

import pytest
import torch
from torch.nn import functional as F

from ofmpnet import models
from ofmpnet.model_inputs import OUTPUT_CHANNELS
from ofmpnet.models.layers.heads import ChannelHeads, JointHead, SeparateHeads
from ofmpnet.models.layers.recurrent_conv import RecurrentConv
from ofmpnet.models.layers.shifted_mlp import ShiftedMLPBlock
from ofmpnet.models.registry import count_parameters

UNETS = ("ofmpnet_ulstm", "ofmpnet_ulstm_h", "ofmpnet_r2attu", "ofmpnet_r2attu_h", "ofmpnet_unext", "ofmpnet_unext_h")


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


def _body(model: torch.nn.Module) -> dict[str, torch.Size]:
    """Shapes of everything but the head."""
    return {name: t.shape for name, t in model.state_dict().items() if not name.startswith("head.")}


def test_r2attu_h_is_r2attu_with_four_sliced_channel_heads():
    """OFPNet's R2AttU_sepHead: the same t = 2 net, then a shared 3x3 conv-BN-ReLU (16 -> 4 x 8 at the small
    preset) and per output channel a 1x1 conv-BN-ReLU (8 -> 8) and a 1x1 conv (8 -> 8), instead of one 1x1 conv."""
    joint, heads = models.create("ofmpnet_r2attu", preset="small"), models.create("ofmpnet_r2attu_h", preset="small")
    assert isinstance(joint.head, JointHead) and isinstance(heads.head, ChannelHeads) and heads.head.sliced
    assert _body(heads) == _body(joint)
    assert {m.steps for m in heads.modules() if isinstance(m, RecurrentConv)} == {2}
    assert list(heads.head.heads) == list(OUTPUT_CHANNELS)
    assert all(head[0][0].in_channels == 8 for head in heads.head.heads.values())
    shared = 16 * 32 * 9 + 2 * 32
    per_channel = 8 * 8 + 2 * 8 + 8 * 8 + 8
    assert count_parameters(heads) - count_parameters(joint) == shared + 4 * per_channel - (16 * 32 + 32)
    unsliced = models.create("ofmpnet_r2attu_h", preset="small", sliced_heads=False)
    assert count_parameters(unsliced) - count_parameters(heads) == 4 * (32 - 8) * 8


def test_plain_unext_is_unext_h_with_one_joint_head():
    plain, heads = models.create("ofmpnet_unext", preset="small"), models.create("ofmpnet_unext_h", preset="small")
    assert isinstance(plain.head, JointHead) and isinstance(heads.head, SeparateHeads)
    assert _body(plain) == _body(heads)
    assert count_parameters(plain.head) == 16 * 32 + 32  # one 1x1 conv, 16 channels -> 8 waypoints x 4


def _mlp_blocks(model: torch.nn.Module) -> list[ShiftedMLPBlock]:
    return [m for m in model.modules() if isinstance(m, ShiftedMLPBlock)]


def test_unext_dropout_and_drop_path_are_off_by_default_and_scheduled_as_ofpnet():
    default = models.create("ofmpnet_unext_h", preset="small")
    assert len(_mlp_blocks(default)) == 4
    assert all(b.dropout.p == 0 and b.drop_path.p == 0 for b in _mlp_blocks(default))
    model = models.create("ofmpnet_unext_h", preset="small", dropout=0.1, drop_path=0.2)
    assert model.state_dict().keys() == default.state_dict().keys()
    assert all(b.dropout.p == 0.1 for b in _mlp_blocks(model))
    # OFPNet: dpr = linspace(0, 0.2, 3); block1 and dblock1 (the first decoded) at dpr[0], block2 and dblock2 at dpr[1].
    assert [s.block.drop_path.p for s in model.token_stages] == pytest.approx([0.0, 0.1])
    decoded = [up.tokens[0].drop_path.p for up in reversed(model.up) if up.tokens is not None]
    assert decoded == pytest.approx([0.0, 0.1])
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        default.train()
        assert torch.equal(default(inputs), default(inputs))
        model.train()
        assert not torch.equal(model(inputs), model(inputs))
        model.eval()
        assert torch.equal(model(inputs), model(inputs))


def test_unext_learns_a_fixed_batch():
    """30 Adam steps on one batch, BCE on the occupancy and L1 on the flow: the loss clearly drops."""
    torch.manual_seed(0)
    model = models.create("ofmpnet_unext_h", preset="small")
    inputs = model.example_inputs(2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():  # targets: the constant-velocity future of these inputs
        target = models.create("cv_grid", preset="small")(inputs)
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
