"""OFMPNet-Swin and its variants (LSTM, CA-LSTM) and their building blocks: the paper-size parameter count
and cost, the token grid and skips, the ConvLSTM decoder over the waypoints, the LSTM trajectory encoder
(an override) and LSTM-based cross-attention, the history flow's channels, dropout, and the fixes over the
original (agents from valid flags, deformable keys from the deformed samples, no NaN for empty scenes)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from ofmpnet import models
from ofmpnet.errors import ConfigError
from ofmpnet.model_inputs import FeatureConfig
from ofmpnet.models.base import crop_to_output
from ofmpnet.models.layers.attention import WaypointCrossAttention
from ofmpnet.models.layers.convlstm import ConvLSTM, ConvLSTMCell
from ofmpnet.models.layers.deformable import FlowGuidedDeformableAttention
from ofmpnet.models.layers.swin import PatchEmbed, SwinStage, WindowAttention
from ofmpnet.models.layers.trajectory import TEMPORAL_ENCODERS, TrajectoryEncoder
from ofmpnet.models.registry import count_macs
from ofmpnet.models.swin import OFMPNetSwin, TemporalMix, WaypointConv, WaypointLSTM

ORIGINAL_PARAMETERS = 13_277_788  # the original OFMPNet (Swin-T, FG-MSA), trainable


def _trainable(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


@pytest.mark.parametrize("name", ["ofmpnet_swin_t", "ofmpnet_lstm", "ofmpnet_ca_lstm"])
def test_paper_size_builds_for_the_challenge_grid(name):
    model = models.create(name)
    assert model.feature_config == FeatureConfig()
    assert model.output_size == (256, 256)
    if name == "ofmpnet_swin_t":
        assert abs(_trainable(model) - ORIGINAL_PARAMETERS) <= 0.1 * ORIGINAL_PARAMETERS


def test_encoder_crops_every_scale_to_the_output_grid():
    model = models.create("ofmpnet_swin_t", preset="small")
    flow, skip_4, skip_8, tokens = model.encoder(model.example_inputs(1))
    h, w = model.output_size
    assert flow.shape == (1, 32, h // 4, w // 4)
    assert skip_4.shape == (1, 32, h // 4, w // 4)
    assert skip_8.shape == (1, 64, h // 8, w // 8)
    assert tokens.shape == (1, 128, h // 16, w // 16)


def test_history_outside_the_output_grid_reaches_the_output():
    """Agents in the input grid's margin are seen: the wide input is encoded before cropping."""
    model = models.create("ofmpnet_swin_t", preset="small").eval()
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(0))
    inputs.history_occupancy.zero_()
    before = model(inputs)
    inputs.history_occupancy[:, 0, :, 10:20, 10:20] = 1.0  # margin: the output grid starts at cell 64
    assert not torch.allclose(model(inputs), before)


def test_grid_not_a_multiple_of_the_stride_is_refused():
    config = dataclasses.replace(FeatureConfig(), input_height_cells=520, input_width_cells=520)
    with pytest.raises(ValueError, match="stride"):
        OFMPNetSwin(config)


def test_no_valid_agent_gives_a_finite_output():
    model = models.create("ofmpnet_swin_t", preset="small")
    inputs = model.example_inputs(2)
    inputs.agent_valid.zero_()
    out = model(inputs)
    assert torch.isfinite(out).all()
    out.mean().backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


@pytest.mark.parametrize("temporal", TEMPORAL_ENCODERS)
def test_trajectory_encoder_with_zero_valid_agents(temporal):
    encoder = TrajectoryEncoder(dim=32, num_heads=4, num_observed=3, temporal=temporal)
    agents = torch.randn(2, 5, 11, 5, requires_grad=True)
    valid = torch.zeros(2, 5, 11, dtype=torch.bool)
    valid[0, 1, 4:] = True  # scene 0: one agent; scene 1: none
    tokens, mask = encoder(agents, torch.zeros(2, 5, 3), valid)
    assert mask.tolist() == [[False, True, False, False, False], [False] * 5]
    assert torch.isfinite(tokens).all()
    assert tokens[1].abs().sum() == 0 and tokens[0, 0].abs().sum() == 0 and tokens[0, 1].abs().sum() > 0
    tokens.sum().backward()
    assert torch.isfinite(agents.grad).all()
    assert agents.grad[0, 1, 4:].abs().sum() > 0 and agents.grad[0, 1, :4].abs().sum() == 0


@pytest.mark.parametrize("temporal", TEMPORAL_ENCODERS)
def test_trajectory_encoder_uses_valid_flags_not_zero_positions(temporal):
    """The SDC sits at (0, 0) at the current step; it must count as a valid agent."""
    encoder = TrajectoryEncoder(dim=16, num_heads=2, temporal=temporal)
    agents = torch.zeros(1, 2, 11, 5)
    valid = torch.zeros(1, 2, 11, dtype=torch.bool)
    valid[0, 0] = True
    tokens, mask = encoder(agents, torch.zeros(1, 2, 3), valid)
    assert mask[0].tolist() == [True, False]
    assert tokens[0, 0].abs().sum() > 0


def test_lstm_trajectory_encoder_reads_the_history_in_order_and_ignores_invalid_steps():
    torch.manual_seed(0)
    encoder = TrajectoryEncoder(dim=16, num_heads=2, temporal="lstm").eval()
    assert not hasattr(encoder, "time_embed")  # the LSTM knows the order; no time embedding to go unused
    agents = torch.randn(1, 2, 11, 5)
    valid = torch.ones(1, 2, 11, dtype=torch.bool)
    valid[0, 1, :3] = False
    types = torch.zeros(1, 2, 3)
    with torch.no_grad():
        reference, _ = encoder(agents, types, valid)
        hidden = agents.clone()
        hidden[0, 1, :3] = 100.0  # values at invalid steps do not matter
        assert torch.allclose(encoder(hidden, types, valid)[0], reference)
        swapped = agents.clone()
        swapped[0, :, [4, 7]] = agents[0, :, [7, 4]]  # the same states in another order
        assert not torch.allclose(encoder(swapped, types, valid)[0], reference, atol=1e-4)


@pytest.mark.parametrize("recurrent", [False, True])
def test_lstm_cross_attention_carries_only_the_waypoints_before(recurrent):
    """The LSTM-based cross-attention runs forward over the waypoints: changing waypoint 1's tokens changes
    waypoints 1 and later, never 0; the per-waypoint blocks stay independent."""
    torch.manual_seed(0)
    block = WaypointCrossAttention(3, dim=16, context_dim=8, attn_dim=8, num_heads=2, hidden_dim=32,
                                   recurrent=recurrent).eval()
    x = torch.randn(1, 3, 5, 16)
    context, valid = torch.randn(1, 4, 8), torch.ones(1, 4, dtype=torch.bool)
    with torch.no_grad():
        reference = block(x, context, valid)
        moved = x.clone()
        moved[:, 1] = torch.randn(1, 5, 16)
        out = block(moved, context, valid)
    assert torch.equal(out[:, 0], reference[:, 0])
    assert not torch.allclose(out[:, 1], reference[:, 1])
    assert torch.allclose(out[:, 2], reference[:, 2]) != recurrent


def test_lstm_variants_cost_about_a_swin_t():
    """The paper's LSTM and CA-LSTM are Swin-T pipelines: more multiply-adds than it (the ConvLSTM gates, the
    cross-attention's LSTM), within 2x (40.5, 55.1 and 55.3 G at paper size). Counted on the meta device, in
    ~3 s, not ~7 s on the CPU (the same counts)."""
    costs = {}
    for name in ("ofmpnet_swin_t", "ofmpnet_lstm", "ofmpnet_ca_lstm"):
        model = models.create(name).eval()
        costs[name] = count_macs(model.to("meta"), model.example_inputs(1).to("meta"))
    assert costs["ofmpnet_swin_t"] < costs["ofmpnet_lstm"] < costs["ofmpnet_ca_lstm"] <= 2 * costs["ofmpnet_swin_t"]


@pytest.mark.parametrize("name", ["ofmpnet_lstm", "ofmpnet_ca_lstm"])
def test_lstm_rows_are_swin_t_with_convlstm_decoder_blocks(name):
    """The LSTM rows' recurrence is in the decoder: the blocks at strides 16 and 8 are ConvLSTMs over the
    waypoints, the 3D convs across waypoints are gone, the stride-4 conv and the branches are Swin-T's; the
    trajectory encoder is Swin-T's attention, and the CA-LSTM adds only the cross-attention's LSTM."""
    swin, model = models.create("ofmpnet_swin_t", "small"), models.create(name, "small")
    decoder = model.decoder
    assert isinstance(decoder.first, WaypointLSTM) and isinstance(decoder.conv_8, WaypointLSTM)
    assert isinstance(swin.decoder.first, WaypointConv) and isinstance(swin.decoder.conv_8, WaypointConv)
    assert decoder.mix_8 is None and decoder.mix_4 is None and isinstance(swin.decoder.mix_8, TemporalMix)
    assert model.trajectory.lstm is None
    not_decoder = {key for key in model.state_dict() if not key.startswith("decoder.")}
    swin_not_decoder = {key for key in swin.state_dict() if not key.startswith("decoder.")}
    if name == "ofmpnet_lstm":
        assert model.cross_attention.recurrent is None and not_decoder == swin_not_decoder
    else:
        assert isinstance(model.cross_attention.recurrent, torch.nn.LSTM)
        added = not_decoder - swin_not_decoder
        assert added and all(key.startswith("cross_attention.recurrent.") for key in added)
        assert swin_not_decoder <= not_decoder
    shared = {key: value.shape for key, value in swin.state_dict().items()
              if key.startswith(("decoder.conv_4.", "decoder.occupancy.", "decoder.flow.", "decoder.skip_"))}
    assert shared and all(model.state_dict()[key].shape == shape for key, shape in shared.items())


def _moved_at(x: torch.Tensor, waypoint: int) -> torch.Tensor:
    moved = x.clone()
    moved[:, waypoint] = torch.randn_like(x[:, waypoint])
    return moved


def test_lstm_decoder_carries_only_the_waypoints_before():
    """Changing the input of waypoint 3 changes the outputs of waypoints 3 and later, never those before: for
    the whole decoder and for each of its two ConvLSTM blocks alone (each carries it forward)."""
    torch.manual_seed(0)
    model = models.create("ofmpnet_lstm", "small").eval()
    decoder, k = model.decoder, model.num_waypoints
    *skips, tokens = model.encoder(model.example_inputs(1, generator=torch.Generator().manual_seed(0)))
    x = torch.randn(1, k, *tokens.shape[1:])
    x_8 = torch.randn(1, k, decoder.first.lstm.cell.hidden_channels, 2 * tokens.shape[2], 2 * tokens.shape[3])
    with torch.no_grad():
        pairs = [(decoder(x, skips), decoder(_moved_at(x, 3), skips)),
                 (decoder.first(x), decoder.first(_moved_at(x, 3))),
                 (decoder.conv_8(x_8), decoder.conv_8(_moved_at(x_8, 3)))]
    for reference, out in pairs:
        torch.testing.assert_close(out[:, :3], reference[:, :3], rtol=0, atol=1e-6)
        assert all((out[:, i] - reference[:, i]).abs().max() > 1e-3 for i in range(3, k))


def test_paper_history_flow_is_its_two_channels():
    """history_flow_features="dxdy" embeds the paper's two flow channels, (dx, dy) / 16: with the default's
    weights for those two and its speed channel's weights zeroed, the two models agree; with the speed
    weights back, they do not. An unknown value is refused."""
    torch.manual_seed(0)
    ours = models.create("ofmpnet_swin_t", "small").eval()
    paper = models.create("ofmpnet_swin_t", "small", history_flow_features="dxdy").eval()
    assert ours.encoder.flow_embed.proj.in_channels == 3 and paper.encoder.flow_embed.proj.in_channels == 2
    state = ours.state_dict()
    key = "encoder.flow_embed.proj.weight"
    paper.load_state_dict({**state, key: state[key][:, :2]})
    inputs = ours.example_inputs(1, generator=torch.Generator().manual_seed(1))
    assert inputs.history_flow.abs().sum() > 0
    with torch.no_grad():
        differing = paper(inputs), ours(inputs)
        ours.encoder.flow_embed.proj.weight[:, 2:].zero_()
        agreeing = paper(inputs), ours(inputs)
    assert (differing[0] - differing[1]).abs().max() > 1e-3
    torch.testing.assert_close(*agreeing, rtol=0, atol=1e-5)
    with pytest.raises(ConfigError, match="history flow features must be one of dxdy_speed, dxdy, not 'dx'"):
        models.create("ofmpnet_swin_t", "small", history_flow_features="dx")
    with pytest.raises(ValueError, match="history flow features"):
        OFMPNetSwin(FeatureConfig(), history_flow_features="dx")


def test_macs_on_the_meta_device_are_the_cpu_count():
    model = models.create("ofmpnet_lstm", "small").eval()
    inputs = model.example_inputs(1)
    assert count_macs(model, inputs) == count_macs(model.to("meta"), inputs.to("meta"))


def test_dropout_is_the_papers_at_paper_size_and_only_acts_in_training():
    rates = {m.p for m in models.create("ofmpnet_ca_lstm").modules() if isinstance(m, torch.nn.Dropout)}
    assert rates == {0.0, 0.1}  # 0.1 in the trajectory and cross-attention layers, 0 in the Swin MLPs as the original
    torch.manual_seed(0)
    model = models.create("ofmpnet_swin_t", preset="small", dropout=0.5)
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        model.train()
        assert not torch.equal(model(inputs), model(inputs))
        model.eval()
        assert torch.equal(model(inputs), model(inputs))


def test_deformable_attention_offsets_change_its_output():
    """Keys and values come from the deformed samples: with the position bias off, moving the offsets
    still changes the output (in the original only the bias saw them)."""
    torch.manual_seed(0)
    attention = FlowGuidedDeformableAttention(32, (8, 8), num_heads=4, num_groups=4, position_bias=False)
    x = torch.randn(2, 32, 8, 8)
    out, offsets = attention(x)
    assert offsets.shape == (2, 4, 2, 8, 8)
    out.square().sum().backward()
    assert attention.offset_proj.weight.grad.abs().sum() > 0
    with torch.no_grad():
        attention.offset_proj.weight.mul_(3.0)
        moved, moved_offsets = attention(x)
    assert not torch.allclose(moved_offsets, offsets)
    assert not torch.allclose(moved, out)


def test_deformable_attention_with_zero_offsets_samples_the_tokens():
    attention = FlowGuidedDeformableAttention(16, (4, 4), num_heads=2, num_groups=2, position_bias=False)
    with torch.no_grad():
        attention.offset_proj.weight.zero_()
    x = torch.randn(1, 16, 4, 4)
    q = attention.proj_q(x).flatten(2).view(1, 2, 8, 16).transpose(-1, -2)
    k, v = attention.proj_kv(x).flatten(2).view(1, 2, 2, 8, 16).transpose(-1, -2).unbind(1)
    expected = attention.proj_out(
        torch.softmax(q @ k.transpose(-1, -2) / 8 ** 0.5, -1).matmul(v).transpose(-1, -2).reshape(1, 16, 4, 4)
    )
    out, _ = attention(x)
    assert torch.allclose(out, expected, atol=1e-5)


def test_shifted_window_mask_keeps_wrapped_regions_apart():
    torch.manual_seed(0)
    attention = WindowAttention(8, 2, (8, 8), window=4, shift=2).eval()
    x = torch.randn(1, 8, 8, 8)
    base = attention(x)
    # After the cyclic shift, cells (0, 0) and (7, 7) share a window but came from opposite corners.
    poked = x.clone()
    poked[0, 0, 0] += 10.0
    out = attention(poked)
    assert torch.allclose(out[0, 7, 7], base[0, 7, 7], atol=1e-6)
    assert not torch.allclose(out[0, 1, 1], base[0, 1, 1])


def _window_attention_one_window_at_a_time(attention: WindowAttention, x: torch.Tensor) -> torch.Tensor:
    """Swin's attention written out per scene, window and head, for comparison."""
    win, shift, heads = attention.window, attention.shift, attention.num_heads
    x = torch.roll(x, (-shift, -shift), dims=(1, 2))
    out = torch.zeros_like(x)
    bias = attention.bias_table[attention.bias_index]  # [N, N, heads]
    for scene in range(x.shape[0]):
        corners = [(r, c) for r in range(0, x.shape[1], win) for c in range(0, x.shape[2], win)]
        for index, (row, col) in enumerate(corners):
            tokens = x[scene, row: row + win, col: col + win].reshape(win * win, -1)
            q, k, v = attention.qkv(tokens).chunk(3, dim=-1)
            mixed = []
            for head, (qh, kh, vh) in enumerate(zip(q.chunk(heads, -1), k.chunk(heads, -1), v.chunk(heads, -1))):
                scores = qh @ kh.T / qh.shape[-1] ** 0.5 + bias[..., head]
                scores = scores + attention.shift_mask[index if shift else 0, 0]
                mixed.append(scores.softmax(-1) @ vh)
            out[scene, row: row + win, col: col + win] = attention.proj(torch.cat(mixed, -1)).view(win, win, -1)
    return torch.roll(out, (shift, shift), dims=(1, 2))


@pytest.mark.parametrize("shift", [0, 2])
def test_window_attention_is_swins_attention_window_by_window(shift):
    """The batched, folded attention (windows in the batch, one broadcast mask) against the plain formula, on
    two different scenes: outputs and relative-position-bias gradients."""
    torch.manual_seed(0)
    attention = WindowAttention(8, 2, (8, 8), window=4, shift=shift)
    x = torch.randn(2, 8, 8, 8)
    weights = torch.randn(2, 8, 8, 8)
    batched = attention(x)
    (batched * weights).sum().backward()
    batched_grad, attention.bias_table.grad = attention.bias_table.grad, None
    plain = _window_attention_one_window_at_a_time(attention, x)
    (plain * weights).sum().backward()
    torch.testing.assert_close(batched, plain, rtol=0, atol=1e-5)
    torch.testing.assert_close(batched_grad, attention.bias_table.grad, rtol=1e-5, atol=1e-5)


def test_swin_stage_downsamples():
    stage = SwinStage(16, depth=2, num_heads=2, resolution=(16, 16), window=8)
    merged, features = stage(torch.randn(2, 16, 16, 16))
    assert merged.shape == (2, 8, 8, 32) and features.shape == (2, 16, 16, 16)


def test_waypoint_cross_attention_blocks_are_independent_and_skip_empty_scenes():
    torch.manual_seed(0)
    block = WaypointCrossAttention(3, dim=16, context_dim=8, attn_dim=8, num_heads=2, hidden_dim=32)
    x = torch.randn(2, 3, 5, 16)
    context = torch.randn(2, 4, 8)
    valid = torch.tensor([[True, True, False, False], [False] * 4])
    out = block(x, context, valid)
    assert torch.equal(out[1], x[1])
    with torch.no_grad():
        block.ffn[3].weight[1].zero_()
        block.ffn[3].bias[1].zero_()
    changed = block(x, context, valid)
    assert torch.allclose(changed[0, 1], x[0, 1]) and torch.allclose(changed[0, [0, 2]], out[0, [0, 2]])
    context[0, 2:] = 100.0  # masked agents do not matter
    assert torch.allclose(block(x, context, valid), changed)


def test_convlstm_runs_a_sequence_and_carries_state():
    torch.manual_seed(0)
    lstm = ConvLSTM(3, 4, kernel_size=3)
    x = torch.randn(2, 5, 3, 6, 6)
    hidden, (h, c) = lstm(x)
    assert hidden.shape == (2, 5, 4, 6, 6) and torch.equal(hidden[:, -1], h) and c.shape == h.shape
    step = lstm.cell(x[:, 0])
    assert torch.allclose(step[0], hidden[:, 0])
    with pytest.raises(ValueError):
        ConvLSTMCell(3, 4, kernel_size=2)


def test_flow_branch_tells_speeds_apart():
    """The flow patch embedding normalises each patch; the speed must survive it (the original kept only
    the direction of motion)."""
    from ofmpnet.models.swin import _flow_features

    model = models.create("ofmpnet_swin_t", preset="small").eval()
    encoder = model.encoder
    embeddings = []
    for speed in (5.0, 20.0, 80.0):
        flow = torch.zeros(1, 2, 16, 16)
        flow[:, 0] = speed
        with torch.no_grad():
            embeddings.append(encoder.flow_norm(encoder.flow_embed(_flow_features(flow))).flatten())
    similarity = torch.nn.functional.cosine_similarity
    assert similarity(embeddings[0], embeddings[1], dim=0) < 0.99
    assert similarity(embeddings[1], embeddings[2], dim=0) < 0.99


def test_present_skip_starts_as_the_paper_model_and_learns():
    torch.manual_seed(0)
    plain = models.create("ofmpnet_swin_t", preset="small")
    torch.manual_seed(0)
    skipping = models.create("ofmpnet_swin_t", preset="small", present_skip=True)
    skipping.load_state_dict(plain.state_dict(), strict=False)
    inputs = plain.example_inputs(2, generator=torch.Generator().manual_seed(1))
    plain.eval(), skipping.eval()
    assert torch.equal(plain(inputs), skipping(inputs))  # zero-initialised: the paper's network
    skipping.train()
    skipping(inputs)[:, :, 0].sum().backward()
    assert skipping.present.logits.weight.grad.abs().sum() > 0
    with torch.no_grad():
        skipping.present.logits.weight.zero_()
        skipping.present.logits.weight[:, 0, 1, 1] = 1.0  # the vehicle now, into every waypoint
        shifted = skipping(inputs) - plain(inputs)
    present = crop_to_output(inputs.history_occupancy[:, 0, -1], skipping.feature_config)
    assert torch.allclose(shifted[:, :, 0], 8.0 * present[:, None].expand_as(shifted[:, :, 0]))
    assert torch.equal(shifted[:, :, 1:], torch.zeros_like(shifted[:, :, 1:]))


def test_lean_flow_features_give_the_outputs_of_the_norm_formula(monkeypatch):
    """The speed feature is elementwise, not a norm over the channel axis (47 ms of a 661 ms paper-size
    forward here): the same features to float rounding, the same outputs within 1e-5."""
    from ofmpnet.models import swin

    def norm_features(flow: torch.Tensor) -> torch.Tensor:  # the formula before
        return torch.cat((flow / swin._FLOW_SCALE_CELLS, torch.log1p(flow.norm(dim=1, keepdim=True))), dim=1)

    flow = torch.randn(2, 2, 64, 64, generator=torch.Generator().manual_seed(0)) * 8
    torch.testing.assert_close(swin._flow_features(flow), norm_features(flow), rtol=0, atol=1e-6)
    torch.manual_seed(0)
    model = models.create("ofmpnet_swin_t", "small").eval()
    inputs = model.example_inputs(2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        lean = model(inputs)
        monkeypatch.setattr(swin, "_flow_features", norm_features)
        before = model(inputs)
    assert not torch.equal(inputs.history_flow, torch.zeros_like(inputs.history_flow))
    torch.testing.assert_close(lean, before, rtol=0, atol=1e-5)


def test_patch_embedding_in_channels_last_is_the_plain_convolution_and_learns_as_it():
    """PatchEmbed convolves in channels_last (3x faster here): the outputs and weight gradients of the plain
    NCHW convolution, permuted, to float rounding; tokens come out contiguous for the LayerNorm."""
    torch.manual_seed(0)
    embed = PatchEmbed(22, 16, patch_size=4)
    x = (torch.rand(2, 22, 64, 64) < 0.1).float()
    weights = torch.randn(2, 16, 16, 16)
    tokens = embed(x)
    (tokens * weights).sum().backward()
    fast_grad, embed.proj.weight.grad = embed.proj.weight.grad, None
    plain = embed.norm(torch.nn.functional.conv2d(x, embed.proj.weight, embed.proj.bias, stride=4).permute(0, 2, 3, 1))
    (plain * weights).sum().backward()
    assert tokens.shape == (2, 16, 16, 16) and tokens.is_contiguous()
    torch.testing.assert_close(tokens, plain, rtol=0, atol=1e-5)
    torch.testing.assert_close(fast_grad, embed.proj.weight.grad, rtol=1e-4, atol=1e-5)  # sums of 512 patches


def test_temporal_mix_is_its_3d_conv_and_learns_as_it():
    """TemporalMix computes its Conv3d (kernel (3, 1, 1) across waypoints) as a 2D conv: the same outputs and
    weight gradients to float rounding."""
    from ofmpnet.models.swin import TemporalMix

    torch.manual_seed(0)
    mix = TemporalMix(6)
    x = torch.randn(2, 8, 6, 5, 7)
    fast = mix(x)
    (fast.square().sum()).backward()
    fast_grad, mix.conv.weight.grad = mix.conv.weight.grad, None
    conv3d = x + torch.nn.functional.elu(mix.conv(x.transpose(1, 2))).transpose(1, 2)
    (conv3d.square().sum()).backward()
    torch.testing.assert_close(fast, conv3d, rtol=0, atol=1e-5)
    torch.testing.assert_close(fast_grad, mix.conv.weight.grad, rtol=1e-5, atol=1e-5)


def test_occluded_temperature_divides_the_occluded_logits_when_predicting_only():
    torch.manual_seed(0)
    model = models.create("ofmpnet_swin_t", preset="small", present_skip=True, occluded_temperature=2.0,
                          output_classes=["vehicles", "pedestrians"])
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(1))
    model.train()
    trained = model(inputs)
    model.eval()
    predicted = model(inputs)
    model.occluded_temperature = 1.0
    plain = model(inputs)
    torch.testing.assert_close(plain, trained)  # the small preset has no dropout: train and eval agree at 1
    torch.testing.assert_close(predicted[:, :, 1], plain[:, :, 1] / 2)  # the vehicles' occluded logits
    keep = [c for c in range(plain.shape[2]) if c != 1]
    assert torch.equal(predicted[:, :, keep], plain[:, :, keep])  # observed, flow, other classes as they were
    assert plain[:, :, 1].abs().max() > 0.1  # the division shows
    for bad in (0.0, -1.0, float("inf")):
        with pytest.raises(ConfigError, match="occluded_temperature must be a finite number above 0"):
            models.create("ofmpnet_swin_t", preset="small", occluded_temperature=bad)
