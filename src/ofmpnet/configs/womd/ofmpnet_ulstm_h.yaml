# Paper row "ULSTM-H": ofmpnet_ulstm with separate occupancy and flow heads. Recipe as ofmpnet_ulstm.yaml.
extends: ../womd.yaml
name: womd_ofmpnet_ulstm_h
model:
  name: ofmpnet_ulstm_h
