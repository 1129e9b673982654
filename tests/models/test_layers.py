"""Blocks of `ofmpnet.models.layers` moved out of the model files: the recurrent conv (`recurrent_conv`),
OFPNet's per-channel heads (`heads`), UNeXt's shift and shifted-MLP block (`shifted_mlp`) and the channels_last
bilinear resizing (`resize`) that every model's decoder uses."""

from __future__ import annotations

import sys

import pytest
import torch
import torch.nn.functional as F

from ofmpnet import models
from ofmpnet.model_inputs import OUTPUT_CHANNELS
from ofmpnet.models.layers.heads import ChannelHeads, join_classes, make_head
from ofmpnet.models.layers.recurrent_conv import RecurrentConv
from ofmpnet.models.layers.resize import bilinear
from ofmpnet.models.layers.shifted_mlp import ShiftedMLPBlock, shift_groups


def test_recurrent_conv_convolves_the_input_plus_the_last_state_at_each_step():
    torch.manual_seed(0)
    layer = RecurrentConv(4, steps=1).eval()
    x = torch.randn(1, 4, 8, 8)
    with torch.no_grad():
        h1 = layer(x)
        layer.steps = 2
        assert torch.allclose(layer(x), layer.conv(x + h1))


@pytest.mark.parametrize("sliced", (True, False))
def test_channel_heads_are_separate(sliced):
    """Output channel c comes from head c alone; sliced, head c sees only shared channels 8c..8c+7."""
    torch.manual_seed(0)
    heads = ChannelHeads(6, num_waypoints=8, sliced=sliced)
    x = torch.randn(2, 6, 5, 5)
    out = heads(x)
    assert out.shape == (2, 8, 4, 5, 5)
    for channel, name in enumerate(OUTPUT_CHANNELS):
        heads.zero_grad()
        (heads(x)[:, :, channel] * torch.randn(2, 8, 5, 5)).sum().backward()
        for other, head in heads.heads.items():
            reached = any(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
            assert reached == (other == name), (name, other)
        rows = heads.shared[0].weight.grad.abs().flatten(1).sum(1) > 0
        expected = torch.arange(32) // 8 == channel if sliced else torch.ones(32, dtype=torch.bool)
        assert torch.equal(rows, expected)
    heads.eval()
    with torch.no_grad():
        shared = heads.shared(x)
        for channel, (name, head) in enumerate(heads.heads.items()):
            part = shared[:, 8 * channel: 8 * channel + 8] if sliced else shared
            assert torch.equal(heads(x)[:, :, channel], head(part))


def test_join_classes_puts_each_classs_occupancy_and_flow_side_by_side():
    occupancy = torch.arange(6.0).view(1, 1, 6, 1, 1)  # class c's pair at 2c, 2c + 1
    assert join_classes(occupancy, occupancy + 10).flatten().tolist() == [0, 1, 10, 11, 2, 3, 12, 13, 4, 5, 14, 15]


def _rows_reached(output: torch.Tensor, conv: torch.nn.Conv2d) -> list[int]:
    """The output rows of `conv` whose weights a random projection of `output` gives a gradient."""
    conv.zero_grad()
    (output * torch.randn(output.shape)).sum().backward(retain_graph=True)
    return (conv.weight.grad.abs().flatten(1).sum(1) > 0).nonzero().flatten().tolist()


@pytest.mark.parametrize("head", ["channel_sliced", "channel", "separate", "joint"])
def test_heads_of_three_classes_give_class_c_channels_4c_to_4c_plus_3(head):
    """Output channel 4c + j of waypoint k comes from the last conv's rows of (k, c, j): the head of output
    channel j (ChannelHeads), the occupancy or the flow head (SeparateHeads), or the joint conv."""
    torch.manual_seed(0)
    k, n = 8, 3
    module = {"channel_sliced": lambda: ChannelHeads(6, k, True, n), "channel": lambda: ChannelHeads(6, k, False, n),
              "separate": lambda: make_head(True, 6, k, n), "joint": lambda: make_head(False, 6, k, n)}[head]()
    out = module(torch.randn(2, 6, 5, 5))
    assert out.shape == (2, k, 4 * n, 5, 5)
    for c in range(n):
        for j, name in enumerate(OUTPUT_CHANNELS):
            part = out[:, 3:4, 4 * c + j]  # waypoint 3
            if head.startswith("channel"):
                conv, row = module.heads[name][-1], 3 * n + c
            elif head == "separate":
                conv, row = (module.occupancy if j < 2 else module.flow)[-1], 3 * 2 * n + 2 * c + j % 2
            else:
                conv, row = module.conv, 3 * 4 * n + 4 * c + j
            assert _rows_reached(part, conv) == [row], (c, name)


def test_shifted_mlp_dropout_and_drop_path_act_on_the_residual_branch():
    torch.manual_seed(0)
    x = torch.randn(64, 8, 4, 4)
    dropped = ShiftedMLPBlock(8, dropout=1.0)
    assert torch.equal(dropped.train()(x), x)  # everything of the branch dropped: the block is the identity
    assert not torch.equal(dropped.eval()(x), x)
    block = ShiftedMLPBlock(8, drop_path=0.5).train()
    with torch.no_grad():
        y, branch = block(x), block.eval()(x) - x
    skipped = torch.tensor([torch.equal(y[i], x[i]) for i in range(64)])
    assert 10 < skipped.sum() < 54  # whole samples skip the branch, about half of them
    assert torch.allclose(y[~skipped], x[~skipped] + 2 * branch[~skipped], atol=1e-5)  # the others scaled by 1 / 0.5


def test_shift_groups_moves_each_group_with_zero_fill():
    x = torch.arange(5 * 6, dtype=torch.float32).view(1, 5, 1, 6).expand(1, 5, 3, 6)
    shifted = shift_groups(x, dim=3, shift_size=5)
    for group, offset in enumerate(range(-2, 3)):
        expected = torch.zeros(3, 6)
        for col in range(6):
            if 0 <= col - offset < 6:
                expected[:, col] = x[0, group, :, col - offset]
        assert torch.equal(shifted[0, group], expected)


def _interpolate(x: torch.Tensor, size=None, scale_factor=None) -> torch.Tensor:
    return F.interpolate(x, size=size, scale_factor=scale_factor, mode="bilinear", align_corners=False)


@pytest.mark.parametrize("resize", ({"scale_factor": 2}, {"size": (16, 11)}), ids=("2x", "size"))
def test_bilinear_is_interpolate_computed_in_channels_last(resize):
    x = torch.randn(2, 5, 9, 7, generator=torch.Generator().manual_seed(0))
    out = bilinear(x, **resize)
    assert not x.is_contiguous(memory_format=torch.channels_last)
    assert out.is_contiguous(memory_format=torch.channels_last)
    torch.testing.assert_close(out, _interpolate(x, **resize), rtol=0, atol=1e-6)


def test_every_model_gives_the_outputs_of_plain_interpolation(monkeypatch):
    """The channels_last resizing changes no model's output beyond 1e-5 (issue 14: the same weights, fp32)."""
    torch.manual_seed(0)
    every = {name: models.create(name, "small").eval() for name in models.list_models()}
    users = [module for module in list(sys.modules.values())
             if module.__name__.startswith("ofmpnet.") and getattr(module, "bilinear", None) is bilinear]
    assert {"ofmpnet.models.swin", "ofmpnet.models.unets"} <= {module.__name__ for module in users}
    for name, model in every.items():
        inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(1))
        with torch.no_grad(), monkeypatch.context() as plain:
            fast = model(inputs)
            for module in users:
                plain.setattr(module, "bilinear", _interpolate)
            torch.testing.assert_close(fast, model(inputs), rtol=0, atol=1e-5, msg=name)
