# ofmpnet_ulstm (small preset, simulated data, 2-core CPU).
extends: ../small.yaml
name: small_ofmpnet_ulstm
model:
  name: ofmpnet_ulstm
