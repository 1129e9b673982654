# Paper row "UNext-H": UNeXt (OFPNet core/models/unext.py) with separate occupancy and flow heads. Recipe
# as ofmpnet_ulstm.yaml; the paper's dropout 0.1 where unext.py has its dropout (rate 0 there).
extends: ../womd.yaml
name: womd_ofmpnet_unext_h
model:
  name: ofmpnet_unext_h
  overrides:
    dropout: 0.1
