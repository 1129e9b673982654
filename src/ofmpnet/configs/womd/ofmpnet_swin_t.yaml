# Paper row "Swin-T": the Swin-T encoder, flow-guided deformable attention, per-waypoint agent
# cross-attention, 3D-conv pyramid decoder; the flow loss without time weights.
extends: ../womd.yaml
name: womd_ofmpnet_swin_t
model:
  name: ofmpnet_swin_t
