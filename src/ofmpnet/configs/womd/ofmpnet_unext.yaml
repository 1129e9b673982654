# UNext (the paper's latency table): UNeXt with one joint head, OFPNet unext.py `UNext(with_head=False)`.
# Recipe and dropout as ofmpnet_unext_h.yaml.
extends: ../womd.yaml
name: womd_ofmpnet_unext
model:
  name: ofmpnet_unext
  overrides:
    dropout: 0.1
