# ofmpnet_unext_h (small preset, simulated data, 2-core CPU).
extends: ../small.yaml
name: small_ofmpnet_unext_h
model:
  name: ofmpnet_unext_h
