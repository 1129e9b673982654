"""Reusable building blocks of the model families (model files hold only architectures and registered builders):
`attention` (masked multi-head attention, pre-norm transformer blocks, per-waypoint agent cross-attention),
`convlstm` (ConvLSTM cell and sequence), `deformable` (flow-guided deformable attention), `heads` (output heads to
[B, K, 4, H, W]: joint, separate occupancy/flow, per-channel), `present` (the present-occupancy skip and its
constant-velocity extrapolation), `recurrent_conv` (R2U-Net's recurrent conv and recurrent residual block), `resize`
(bilinear resizing in channels_last), `shifted_mlp` (UNeXt's channel LayerNorm, shift, shifted-MLP block, token
stage and additive decoder stage), `swin` (Swin Transformer patch embedding, windowed attention, blocks, stages,
drop path), `trajectory` (the agent trajectory encoder) and `unet` (conv-BN-ReLU, U-Net encoder, attention-gated
decoder)."""
