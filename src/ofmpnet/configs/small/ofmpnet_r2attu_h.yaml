# ofmpnet_r2attu_h (small preset, simulated data, 2-core CPU): not a paper row, OFPNet's R2AttU_sepHead
# (separate heads) reading of the R2AttU; the paper's R2AttU-T2 is ofmpnet_r2attu.
extends: ../small.yaml
name: small_ofmpnet_r2attu_h
model:
  name: ofmpnet_r2attu_h
