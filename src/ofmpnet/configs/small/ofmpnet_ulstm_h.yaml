# ofmpnet_ulstm_h (small preset, simulated data, 2-core CPU).
extends: ../small.yaml
name: small_ofmpnet_ulstm_h
model:
  name: ofmpnet_ulstm_h
