# ofmpnet_unext (small preset, simulated data, 2-core CPU).
extends: ../small.yaml
name: small_ofmpnet_unext
model:
  name: ofmpnet_unext
