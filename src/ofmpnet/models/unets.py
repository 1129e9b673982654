"""U-Net family on the output grid: U-Net-LSTM (ULSTM), recurrent residual attention U-Net (R2AttU), UNeXt.

Inputs are brought to the output grid by a centre crop (`base.grid_sequence` / `base.grid_stack`). This
file holds the three architectures and their registered builders; their blocks are in `layers` (`unet`,
`heads`, `recurrent_conv`, `shifted_mlp`). Fixes over OFPNet:

- ULSTM: the ConvLSTMs at 1/2 and 1/8 scale run over all 11 history frames (every frame through the
  shared encoder), and their last state is decoded to all waypoints at once. OFPNet's unet_lstm.py has
  two modes: `sequence=True` (its default) runs them over the first 8 of the 11 frames and decodes each
  of the 8 states as one waypoint; `sequence=False` feeds them the stacked frames as one step, so the
  hidden-to-gate half of their weights never gets a gradient. Ours is a reconstruction between the two.
- R2AttU: the recurrent conv (`layers.recurrent_conv`) really recurs, h = f(x), then `steps` times
  h = f(x + h); OFPNet's unet_nest.py version (the `R2AttU_Net` its scripts import) computed f(x + x)
  after overwriting x, the same output for any t. Its unet_head.py and wnet.py copies recur as here.

Paper rows: `ofmpnet_ulstm` is the "ULSTM" row as OFPNet's code has it (see `UNetLSTM`); `ofmpnet_r2attu`
(one joint head, t = 2) is the paper's only R2AttU, "a dual recurrent residual convolutional neural network
based on U-Net encoder-decoder architecture with attention mechanism named (R2AttU)" (ofmpnet.tex:245),
R2AttU-T2 (ofmpnet.tex:212, 485): "R2" in R2U-Net (Alom et al.) is "recurrent residual", so "dual recurrent
residual" reads as the R2 of the name and "T2" as t = 2. `ofmpnet_r2attu_h` (OFPNet's R2AttU_sepHead) is the
separate-heads reading of "dual", kept registered but not a paper row.

Of OFPNet's U-Net models only unext.py has dropout and drop path (in the shifted-MLP blocks, rate 0 by
default and in every script); UNeXt takes both here at the same places, default 0.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from ofmpnet.model_inputs import VEHICLES_ONLY, FeatureConfig, ModelInputs
from ofmpnet.models.base import FRAME_CHANNELS, OccupancyFlowModel, build, grid_sequence, grid_stack, stacked_channels
from ofmpnet.models.layers.convlstm import ConvLSTM
from ofmpnet.models.layers.heads import ChannelHeads, make_head
from ofmpnet.models.layers.recurrent_conv import RRCNNBlock
from ofmpnet.models.layers.resize import bilinear
from ofmpnet.models.layers.shifted_mlp import TokenStage, UpAdd
from ofmpnet.models.layers.unet import UNetDecoder, UNetEncoder, conv_bn_relu
from ofmpnet.models.registry import register_model


class UNetLSTM(OccupancyFlowModel):
    """U-Net whose encoder sees every history frame (shared weights, frames batched); at the
    `recurrent_levels` a ConvLSTM runs over the frames and its last hidden state is the level's feature,
    elsewhere the current frame's feature is. Decoded to all waypoints at once by one head, or by
    separate occupancy and flow heads.

    OFPNet's UNet_LSTM (core/models/unet_lstm.py), which the paper's "ULSTM" row comes from: OFPNet's
    README.md:19 reports for "UNet_LSTM" exactly that row's validation metrics (0.6559 0.4007 0.1227 0.0261
    20.5876 0.5768 0.4280, ofmpnet.tex:433), as README.md:22 "unext_head" does the UNext-H row
    (ofmpnet.tex:435). The paper's text ("we replace the residual convolutional layers in (R2AttU) with LSTM
    blocks", ofmpnet.tex:248) and figure (UNet-Encoder -> UpSample -> ConvLSTM -> Conv-2D heads) describe
    another network; we build the one whose numbers the row reports (unet_lstm.py:285 `UNet_LSTM`)."""

    def __init__(
        self, feature_config: FeatureConfig, widths: Sequence[int] = (64, 128, 256, 512),
        recurrent_levels: Sequence[int] = (1, 3), separate_heads: bool = False,
        output_classes: Sequence[str] = VEHICLES_ONLY,
    ) -> None:
        super().__init__(feature_config, output_classes)
        self.encoder = UNetEncoder(FRAME_CHANNELS, widths)
        self.recurrent = nn.ModuleDict(
            {str(level): ConvLSTM(widths[level], widths[level]) for level in recurrent_levels}
        )
        self.decoder = UNetDecoder(widths)
        self.head = make_head(separate_heads, widths[0], self.num_waypoints, len(self.output_classes))

    def forward(self, inputs: ModelInputs) -> torch.Tensor:
        frames = grid_sequence(inputs, self.feature_config)
        batch, steps = frames.shape[:2]
        features = []
        for level, feature in enumerate(self.encoder(frames.flatten(0, 1))):
            feature = feature.unflatten(0, (batch, steps))
            lstm = self.recurrent[str(level)] if str(level) in self.recurrent else None
            features.append(feature[:, -1] if lstm is None else lstm(feature)[1][0])
        return self.head(self.decoder(features))


class R2AttUNet(OccupancyFlowModel):
    """R2AttU-Net (recurrent residual blocks of `steps` recurrences, attention-gated skips) over the stacked
    history frames; one joint head (the paper's R2AttU-T2 at steps 2), or OFPNet's per-channel `ChannelHeads`
    (`separate_heads`, `sliced_heads`: R2AttU_sepHead, not a paper row)."""

    def __init__(
        self, feature_config: FeatureConfig, widths: Sequence[int] = (64, 128, 256, 512, 1024), steps: int = 2,
        separate_heads: bool = False, sliced_heads: bool = True, output_classes: Sequence[str] = VEHICLES_ONLY,
    ) -> None:
        super().__init__(feature_config, output_classes)
        block = functools.partial(RRCNNBlock, steps=steps)
        self.encoder = UNetEncoder(stacked_channels(feature_config), widths, block)
        self.decoder = UNetDecoder(widths, block, gated=True)
        classes = len(self.output_classes)
        self.head = (
            ChannelHeads(widths[0], self.num_waypoints, sliced_heads, classes) if separate_heads
            else make_head(False, widths[0], self.num_waypoints, classes)
        )

    def forward(self, inputs: ModelInputs) -> torch.Tensor:
        return self.head(self.decoder(self.encoder(grid_stack(inputs, self.feature_config))))


class UNeXt(OccupancyFlowModel):
    """UNeXt (Valanarasu & Patel, 2022) over the stacked history frames: conv stages (conv-BN-ReLU, 2x
    max-pool), then tokenised shifted-MLP stages down to 1/32 scale; a decoder of additive skips; separate
    occupancy and flow heads (or one joint head) at full resolution.

    `dropout` acts in every shifted-MLP block; `drop_path` is scheduled as OFPNet unext.py's: rates
    linspace(0, drop_path, stages + 1), encoder token stage i and the i-th tokenised decoder stage (deepest
    first) at rate i (so 0 and drop_path / 2 for two stages)."""

    def __init__(
        self, feature_config: FeatureConfig, conv_widths: Sequence[int] = (64, 128, 256),
        token_widths: Sequence[int] = (512, 512), separate_heads: bool = True, dropout: float = 0.0,
        drop_path: float = 0.0, output_classes: Sequence[str] = VEHICLES_ONLY,
    ) -> None:
        super().__init__(feature_config, output_classes)
        ins = [stacked_channels(feature_config), *conv_widths[:-1]]
        self.conv_stages = nn.ModuleList(conv_bn_relu(i, o) for i, o in zip(ins, conv_widths))
        ins = [conv_widths[-1], *token_widths[:-1]]
        rates = torch.linspace(0, drop_path, len(token_widths) + 1).tolist()
        self.token_stages = nn.ModuleList(
            TokenStage(i, o, dropout, rate) for i, o, rate in zip(ins, token_widths, rates)
        )
        widths = [*conv_widths, *token_widths]
        # Decoder stage i goes from width i + 1 to width i; the deepest len(token_widths) stages are tokenised,
        # the j-th decoded of them (j = 0 the deepest) at drop-path rate j.
        tokenised = {len(widths) - 2 - j: rate for j, rate in zip(range(len(token_widths)), rates)}
        self.up = nn.ModuleList(
            UpAdd(widths[i + 1], widths[i], i in tokenised, dropout, tokenised.get(i, 0.0))
            for i in range(len(widths) - 1)
        )
        self.final = conv_bn_relu(conv_widths[0], conv_widths[0])
        self.head = make_head(separate_heads, conv_widths[0], self.num_waypoints, len(self.output_classes))

    def forward(self, inputs: ModelInputs) -> torch.Tensor:
        x = grid_stack(inputs, self.feature_config)
        size = x.shape[-2:]
        skips = []
        for stage in self.conv_stages:
            x = F.max_pool2d(stage(x), 2)
            skips.append(x)
        for stage in self.token_stages:
            x = stage(x)
            skips.append(x)
        for up, skip in zip(reversed(self.up), reversed(skips[:-1])):
            x = up(x, skip)
        x = bilinear(self.final(x), size)
        return self.head(x)


_ULSTM = {"paper": {"widths": (64, 128, 256, 512)}, "small": {"widths": (16, 32, 64, 128)}}
_R2ATTU = {"paper": {"widths": (64, 128, 256, 512, 1024)}, "small": {"widths": (16, 32, 64, 128, 256)}}
_UNEXT = {
    "paper": {"conv_widths": (64, 128, 256), "token_widths": (512, 512)},
    "small": {"conv_widths": (16, 32, 64), "token_widths": (128, 128)},
}


@register_model
def ofmpnet_ulstm(preset: str = "paper", **overrides) -> UNetLSTM:
    """The paper's "ULSTM" row as OFPNet's UNet_LSTM (whose metrics it reports, see `UNetLSTM`): U-Net
    64-128-256-512 with ConvLSTMs over the history at 1/2 and 1/8 scale, one joint head."""
    return build(UNetLSTM, _ULSTM, preset, {"separate_heads": False, **overrides})


@register_model
def ofmpnet_ulstm_h(preset: str = "paper", **overrides) -> UNetLSTM:
    """`ofmpnet_ulstm` with separate occupancy and flow heads."""
    return build(UNetLSTM, _ULSTM, preset, {"separate_heads": True, **overrides})


@register_model
def ofmpnet_r2attu(preset: str = "paper", **overrides) -> R2AttUNet:
    """The paper's R2AttU (R2AttU-T2, ofmpnet.tex:212, 245, 432, 485): recurrent residual attention U-Net,
    t = 2 recurrent steps, one joint head (OFPNet's R2AttU_Net)."""
    return build(R2AttUNet, _R2ATTU, preset, overrides)


@register_model
def ofmpnet_r2attu_h(preset: str = "paper", **overrides) -> R2AttUNet:
    """Not a paper row: `ofmpnet_r2attu` (t = 2) with OFPNet's four per-channel heads, sliced, the
    separate-heads reading of the paper's "dual" R2AttU (ofmpnet.tex:245, where "dual recurrent residual" reads
    as the R2 of the name; the row is `ofmpnet_r2attu`). It is OFPNet's unet_head.py
    `R2AttU_sepHead(t=2, sliced_head=True)`, the separate-head R2AttU that its train.py trained at t = 2 and its
    submit.py ran. (Its wnet.py `WNet`, two R2AttU nets for occupancy and flow, exists only at t = 1 and was
    never evaluated or submitted: not built.)"""
    return build(R2AttUNet, _R2ATTU, preset, {"separate_heads": True, **overrides})


@register_model
def ofmpnet_unext_h(preset: str = "paper", **overrides) -> UNeXt:
    """UNeXt (3 conv stages, 2 shifted-MLP token stages) with separate occupancy and flow heads."""
    return build(UNeXt, _UNEXT, preset, {"separate_heads": True, **overrides})


@register_model
def ofmpnet_unext(preset: str = "paper", **overrides) -> UNeXt:
    """`ofmpnet_unext_h` with one joint 1x1 head: OFPNet unext.py `UNext(with_head=False)`, whose output is its
    1x1 `final` conv to all 8 x 4 channels (the "unext" row of OFPNet's README.md), for the plain UNext of
    the paper's latency table."""
    return build(UNeXt, _UNEXT, preset, {"separate_heads": False, **overrides})
