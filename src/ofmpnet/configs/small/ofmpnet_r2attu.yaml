# ofmpnet_r2attu (small preset, simulated data, 2-core CPU).
extends: ../small.yaml
name: small_ofmpnet_r2attu
model:
  name: ofmpnet_r2attu
