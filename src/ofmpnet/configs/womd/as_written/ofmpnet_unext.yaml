# UNext (the paper's latency table), trained as the paper writes (../../womd_as_written.yaml). The code
# recipe's is ../ofmpnet_unext.yaml, with the same model (tests/test_train.py checks).
extends: ../../womd_as_written.yaml
name: womd_as_written_ofmpnet_unext
model:
  name: ofmpnet_unext
  overrides:
    dropout: 0.1  # as ../ofmpnet_unext.yaml
