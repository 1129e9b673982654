# Not a paper row: ofmpnet_r2attu (t = 2) with a head per output channel, OFPNet's R2AttU_sepHead
# (core/models/unet_head.py, t = 2, four sliced heads), the separate-heads reading of the paper's "dual"
# R2AttU. The paper's only R2AttU row (ofmpnet.tex:245, 432, 485) is ofmpnet_r2attu. Recipe as
# ofmpnet_ulstm.yaml (OFPNet's R2AttU has no dropout).
extends: ../womd.yaml
name: womd_ofmpnet_r2attu_h
model:
  name: ofmpnet_r2attu_h
