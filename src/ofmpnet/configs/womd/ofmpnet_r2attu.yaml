# Paper row "R2AttU" / "R2AttU-T2" (ofmpnet.tex:212, 245, 432, 485): recurrent residual ("R2") attention
# U-Net with t = 2 recurrent steps and one joint head (OFPNet R2AttU_Net). Recipe as ofmpnet_ulstm.yaml;
# OFPNet's R2AttU has no dropout.
extends: ../womd.yaml
name: womd_ofmpnet_r2attu
model:
  name: ofmpnet_r2attu
